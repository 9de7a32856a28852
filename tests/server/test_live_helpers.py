"""The test/demo helpers of synth.live say what they waited for when they give up."""

from __future__ import annotations

import pytest

from shared.manifest import read_manifest
from synth.live import _wait_until_checked, make_session


def test_waiting_for_verification_names_the_unchecked_session(server, tmp_path):
    session_dir = make_session(tmp_path, segments=1, frames=3, seed=41)
    manifest = read_manifest(session_dir)
    with server.client(server.device_token) as c:
        r = c.put(
            f"/api/v1/sessions/{manifest.session_id}/manifest",
            content=manifest.model_dump_json(),
            headers={"Content-Type": "application/json"},
        )
        assert r.status_code == 200, r.text
    # its segment never arrives, so the session stays "receiving"
    with pytest.raises(TimeoutError, match=rf"{manifest.session_id} \(receiving\)"):
        _wait_until_checked(server.url, server.user_token, [manifest.session_id], timeout_s=0.5)
