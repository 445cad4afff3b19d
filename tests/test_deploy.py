"""deploy/: the systemd unit passes `systemd-analyze verify`, and the daemon speaks sd_notify to it."""

from __future__ import annotations

import itertools
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.fixtures.bundles import make_test_bundle
from tests.runtime.mavlink_peer import AutopilotPeer
from vcrl.core.frames import yaw_ned_from_enu

ROOT = Path(__file__).resolve().parent.parent
UNIT = ROOT / "deploy" / "vcrl-daemon.service"
INSTALLED = "/opt/vcrl/venv/bin/vcrl"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="needs systemd-analyze (systemd)")
def test_the_unit_file_verifies(tmp_path: Path) -> None:
    # The unit names the robot's install prefix; here the same unit points at this checkout's vcrl.
    vcrl = Path(sys.executable).with_name("vcrl")
    text = UNIT.read_text(encoding="utf-8")
    assert INSTALLED in text and "WatchdogSec=" in text and "Type=notify" in text
    # The guardian must outlive the daemon's death long enough to send the stop: not KillMode=mixed.
    assert "\nKillMode=control-group\n" in text and "SendSIGKILL=no" not in text
    unit = tmp_path / UNIT.name
    unit.write_text(text.replace(INSTALLED, str(vcrl)), encoding="utf-8")
    proc = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "vcrl-daemon.service" not in proc.stderr, proc.stderr  # no warning about the unit itself


def test_the_daemon_notifies_ready_and_pings_the_watchdog_from_its_loop(tmp_path: Path) -> None:
    bundle = make_test_bundle(tmp_path / "bundle", subtask_ids=["c0"])
    address = str(tmp_path / "notify.sock")
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    listener.bind(address)
    listener.settimeout(0.1)
    env = {**os.environ, "NOTIFY_SOCKET": address, "WATCHDOG_USEC": "400000"}
    messages: list[tuple[float, str]] = []
    with AutopilotPeer(north=0.0, east=-26.0, yaw_ned=yaw_ned_from_enu(0.0)).start() as peer:
        proc = subprocess.Popen(
            [sys.executable, "-m", "vcrl.runtime", str(bundle), "--connect", peer.url, "--rt-priority", "0",
             "--json-log", "--record-dir", str(tmp_path)],
            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )
        end = time.monotonic() + 8.0
        while time.monotonic() < end:
            try:
                messages.append((time.monotonic(), listener.recv(4096).decode()))
            except TimeoutError:
                continue
            if sum(text == "WATCHDOG=1" for _, text in messages) >= 8:
                break
        live = len(messages)  # stamped as they came; the rest is read after the daemon ended
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
        try:
            while True:
                messages.append((time.monotonic(), listener.recv(4096).decode()))
        except TimeoutError:
            pass
    listener.close()
    assert proc.returncode == 128 + signal.SIGTERM, err
    texts = [text for _, text in messages]
    assert texts[0].startswith("READY=1\nSTATUS=bundle ")
    pings = [t for t, text in messages[:live] if text == "WATCHDOG=1"]
    assert len(pings) >= 8
    gaps = [b - a for a, b in itertools.pairwise(pings)]
    # Every half period (0.2 s); a loaded machine may delay one, never past the watchdog's 0.4 s twice over.
    assert sorted(gaps)[len(gaps) // 2] == pytest.approx(0.2, abs=0.05)
    assert max(gaps) < 2.0
    assert texts[-1].startswith("STOPPING=1")
    assert len(list(tmp_path.glob("flight-*"))) == 1  # --record-dir made a fresh record
