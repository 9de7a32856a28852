"""A device uploader process that SIGKILLs itself after sending N bytes on its sockets.

Run as a script: URL TOKEN SESSION_ID FILE SHA256 STATE_FILE KILL_AFTER CHUNK CHECKSUM.
The kill lands inside a send, so the server sees a body cut at an arbitrary byte.
"""

from __future__ import annotations

import os
import signal
import socket
import sys
from pathlib import Path

from device.uploader import ServerApi, StateStore, upload_file


def _die_after(limit: int) -> None:
    original = socket.socket.sendall
    sent = 0

    def sendall(self, data, *args):
        nonlocal sent
        data = bytes(data)
        if sent + len(data) >= limit:
            original(self, data[: limit - sent], *args)
            os.kill(os.getpid(), signal.SIGKILL)
        sent += len(data)
        return original(self, data, *args)

    socket.socket.sendall = sendall


def main(argv: list[str]) -> None:
    url, token, session_id, file, sha, state, kill_after, chunk, checksum = argv
    if int(kill_after) > 0:
        _die_after(int(kill_after))
    api = ServerApi(url, token)
    upload_file(
        api, StateStore(Path(state)), session_id, Path(file), sha, int(chunk), checksum == "1"
    )
    print("uploaded")


if __name__ == "__main__":
    main(sys.argv[1:])
