#!/usr/bin/env bash
# The recorder on the Pi's architecture: a Debian bookworm arm64 root under qemu-user
# emulation, `pip install '.[device]'` there, a 10 s recording from synthetic cameras with
# mock GPIO checked like on x86 (record_check.py), then `vitamin-device cameras`, `record`
# + `status`, SIGKILL and `recover`. Needs root (debootstrap, chroot, binfmt_misc).
# The root is kept in $ARM64_ROOT (default /var/tmp/vitamin-arm64) for the next run.
set -euo pipefail
cd "$(dirname "$0")/../.."
ROOT=${ARM64_ROOT:-/var/tmp/vitamin-arm64}
MIRROR=${DEBIAN_MIRROR:-http://deb.debian.org/debian}
LOG=${ARM64_LOG:-$ROOT.log}
NICE="nice -n ${ARM64_NICE:-10}"
t0=$(date +%s)
phase() { echo "== $1 ($(( $(date +%s) - t0 )) s)"; }

[ "$(id -u)" = 0 ] || { echo "run as root (debootstrap, chroot, binfmt_misc)"; exit 1; }
command -v debootstrap >/dev/null && [ -x /usr/bin/qemu-aarch64-static ] || {
  apt-get update -qq && apt-get install -y -qq qemu-user-static debootstrap binfmt-support; }
mountpoint -q /proc/sys/fs/binfmt_misc || mount -t binfmt_misc binfmt_misc /proc/sys/fs/binfmt_misc
[ -e /proc/sys/fs/binfmt_misc/qemu-aarch64 ] || update-binfmts --enable qemu-aarch64

if [ ! -x "$ROOT/usr/bin/python3" ]; then
  phase "debootstrap bookworm arm64 into $ROOT"
  $NICE debootstrap --arch=arm64 --variant=minbase \
    --include=python3,python3-venv,python3-pip,python3-dev,ca-certificates \
    bookworm "$ROOT" "$MIRROR" >"$LOG" 2>&1 || {
      tail -20 "$LOG"
      for m in proc sys; do mountpoint -q "$ROOT/$m" && umount "$ROOT/$m"; done  # left by debootstrap
      echo "debootstrap failed: see $ROOT/debootstrap/debootstrap.log; remove $ROOT to start over"
      exit 1
    }
fi

phase "copy the checkout"
rm -rf "$ROOT/src" && mkdir -p "$ROOT/src"
git ls-files -co --exclude-standard -z | tar --null -T - -cf - | tar -xf - -C "$ROOT/src"
cp /etc/resolv.conf "$ROOT/etc/resolv.conf"
# the host's trust store, for a network whose proxy signs with its own CA
cp "${SSL_CERT_FILE:-/etc/ssl/certs/ca-certificates.crt}" "$ROOT/etc/ssl/certs/host-ca.crt"
mountpoint -q "$ROOT/proc" || mount -t proc proc "$ROOT/proc"
mountpoint -q "$ROOT/dev" || mount --bind /dev "$ROOT/dev"
trap 'umount "$ROOT/proc" "$ROOT/dev" 2>/dev/null || true' EXIT
in_root() { $NICE chroot "$ROOT" /usr/bin/env -i PATH=/opt/venv/bin:/usr/bin:/bin HOME=/root \
  LANG=C.UTF-8 GPIOZERO_PIN_FACTORY=mock PIP_CERT=/etc/ssl/certs/host-ca.crt \
  PIP_DISABLE_PIP_VERSION_CHECK=1 "$@"; }

phase "pip install '.[device]' (arm64, emulated)"
[ -x "$ROOT/opt/venv/bin/python" ] || in_root python3 -m venv /opt/venv
in_root /opt/venv/bin/pip install --quiet --upgrade pip
in_root /opt/venv/bin/pip install -v '/src[device]' >"$ROOT/pip.log" 2>&1 || { tail -30 "$ROOT/pip.log"; exit 1; }
echo "wheels built from source (none means every dependency had an aarch64 wheel):"
grep -oE "Building wheel for [^ ]+" "$ROOT/pip.log" | sed 's/Building wheel for /  /' | sort -u \
  | grep -v '^  vitamin$' || echo "  none"
grep -oE "^Successfully installed .*" "$ROOT/pip.log" | fold -s -w 100

phase "10 s recording, synthetic cameras, mock GPIO"
rm -rf "$ROOT/work" && mkdir -p "$ROOT/work"
in_root python /src/scripts/arm64/record_check.py /work/check --seconds 10

phase "vitamin-device cameras / record + status / SIGKILL / recover"
cat >"$ROOT/work/device.toml" <<TOML
device_id = "arm64-cli"
data_dir = "/work/cli"
start_session_at_boot = true
[[cameras]]
name = "sync"
source = "synthetic"
TOML
in_root vitamin-device cameras
in_root vitamin-device record -c /work/device.toml >"$ROOT/work/record.log" 2>&1 &
rec=$!
for _ in $(seq 60); do
  in_root vitamin-device status -c /work/device.toml >"$ROOT/work/status.json" 2>/dev/null && break
  sleep 1
done
cat "$ROOT/work/status.json"
grep -q '"running": true' "$ROOT/work/status.json" || { cat "$ROOT/work/record.log"; exit 1; }
sleep 3
pkill -KILL -P "$rec" 2>/dev/null || true; kill -KILL "$rec" 2>/dev/null || true; wait "$rec" || true
in_root vitamin-device recover /work/cli | tee "$ROOT/work/recover.json"
grep -q '"session_id"' "$ROOT/work/recover.json"
phase "arm64 check passed"
