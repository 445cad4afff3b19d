"""The failsafe audit's model over the parameters real firmware has (old and new Rover, PX4), at defaults and fixed."""

from __future__ import annotations

import math

import pytest

from vcrl.runtime.audit import GUARDIAN_REACTION, ardupilot_stop, audit
from vcrl.runtime.link import Profile

ROVER_4X_DEFAULTS = {"FS_GCS_ENABLE": 0.0, "FS_ACTION": 2.0, "FS_TIMEOUT": 1.5, "SYSID_MYGCS": 255.0}
"""Rover 4.0-4.4: no FS_GCS_TIMEOUT (the loss is a hard-coded 2 s)."""
ROVER_NEW_DEFAULTS = {**ROVER_4X_DEFAULTS, "FS_GCS_TIMEOUT": 5.0}
"""Newer Rover: FS_GCS_TIMEOUT, default 5 s."""
PX4_DEFAULTS = {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0.0, "NAV_DLL_ACT": 0.0, "COM_DL_LOSS_T": 10.0}
# loss + FS_TIMEOUT + two 10 Hz checks + one 50 Hz loop pass
SMALLEST = 2.0 + 1.0 + 0.2 + 0.02


def test_rover_4x_defaults_are_refused_and_the_fix_gives_2_s_plus_fs_timeout() -> None:
    result = audit(Profile.ARDUPILOT, ROVER_4X_DEFAULTS, system_id=1)
    assert result.daemon_death == GUARDIAN_REACTION <= result.limit
    assert not result.ok and math.isinf(result.companion_death)
    assert "FS_GCS_ENABLE=0" in result.companion_how and "SYSID_MYGCS=255" in result.companion_how
    assert result.fix == {"FS_GCS_ENABLE": 1.0, "SYSID_MYGCS": 1.0, "FS_TIMEOUT": 1.0}
    again = audit(Profile.ARDUPILOT, {**ROVER_4X_DEFAULTS, **result.fix}, system_id=1)
    assert again.ok and again.fix == {}
    assert again.companion_death == pytest.approx(SMALLEST)  # not FS_TIMEOUT alone
    assert "Rover 4.x's hard-coded 2 s" in again.companion_how and "2.00-3.22 s after" in again.companion_how


def test_newer_rover_defaults_are_refused_and_the_fix_sets_fs_gcs_timeout_to_its_smallest_value() -> None:
    result = audit(Profile.ARDUPILOT, ROVER_NEW_DEFAULTS, system_id=3)
    assert not result.ok
    assert result.fix == {"FS_GCS_ENABLE": 1.0, "SYSID_MYGCS": 3.0, "FS_TIMEOUT": 1.0, "FS_GCS_TIMEOUT": 2.0}
    again = audit(Profile.ARDUPILOT, {**ROVER_NEW_DEFAULTS, **result.fix}, system_id=3)
    assert again.ok and again.companion_death == pytest.approx(SMALLEST)


def test_newer_rover_enabled_at_its_default_timeout_is_too_slow_and_only_the_timeouts_are_fixed() -> None:
    params = {"FS_GCS_ENABLE": 1.0, "FS_ACTION": 2.0, "FS_TIMEOUT": 1.5, "FS_GCS_TIMEOUT": 5.0, "SYSID_MYGCS": 1.0}
    result = audit(Profile.ARDUPILOT, params, system_id=1)
    assert result.companion_death == pytest.approx(5.0 + 1.5 + 0.22) and not result.ok
    assert result.fix == {"FS_TIMEOUT": 1.0, "FS_GCS_TIMEOUT": 2.0}
    assert "--fix-params sets FS_TIMEOUT=1, FS_GCS_TIMEOUT=2" in result.describe()


def test_a_do_nothing_action_and_another_gcs_id_are_named_and_fixed() -> None:
    params = {"FS_GCS_ENABLE": 2.0, "FS_ACTION": 0.0, "FS_TIMEOUT": 1.0, "SYSID_MYGCS": 255.0}
    result = audit(Profile.ARDUPILOT, params, system_id=1)
    assert "FS_ACTION=0: the failsafe does nothing" in result.companion_how
    assert "SYSID_MYGCS=255: it watches another system than ours (1)" in result.companion_how
    assert result.fix == {"SYSID_MYGCS": 1.0, "FS_ACTION": 2.0}  # FS_GCS_ENABLE 2 acts in GUIDED as well


def test_the_heartbeat_period_sets_the_earliest_stop_not_the_latest() -> None:
    fixed = {"FS_GCS_ENABLE": 1.0, "FS_ACTION": 2.0, "FS_TIMEOUT": 1.0, "SYSID_MYGCS": 1.0}
    at_1_hz, at_4_hz = ardupilot_stop(fixed, 1, heartbeat_period=1.0), ardupilot_stop(fixed, 1, heartbeat_period=0.25)
    assert at_1_hz.latest == at_4_hz.latest == pytest.approx(SMALLEST)
    assert (at_1_hz.earliest, at_4_hz.earliest) == (2.0, 2.75)


def test_without_the_guardian_rover_is_refused_whatever_its_parameters() -> None:
    fixed = {"FS_GCS_ENABLE": 1.0, "FS_ACTION": 2.0, "FS_TIMEOUT": 1.0, "SYSID_MYGCS": 1.0}
    result = audit(Profile.ARDUPILOT, fixed, system_id=1, guardian=False)
    assert result.daemon_death == pytest.approx(3.02) and "GUIDED's 3 s target timeout" in result.daemon_how
    assert not result.ok and result.fix == {}
    assert "no parameter values bring it within the limits" in result.describe()
    assert audit(Profile.ARDUPILOT, fixed, system_id=1, guardian=False, limit=3.5).ok


def test_a_firmware_limit_below_what_the_firmware_can_do_has_no_fix() -> None:
    result = audit(Profile.ARDUPILOT, ROVER_4X_DEFAULTS, system_id=1, firmware_limit=3.0)
    assert not result.ok and result.fix == {}


def test_px4_defaults_pass_with_and_without_the_guardian_and_a_long_offboard_loss_timeout_does_not() -> None:
    assert audit(Profile.PX4, PX4_DEFAULTS, system_id=1).ok
    unguarded = audit(Profile.PX4, PX4_DEFAULTS, system_id=1, guardian=False)
    assert unguarded.ok and unguarded.daemon_death == pytest.approx(1.02)
    slow = audit(Profile.PX4, {**PX4_DEFAULTS, "COM_OF_LOSS_T": 5.0}, system_id=1)
    assert not slow.ok and slow.fix == {"COM_OF_LOSS_T": 1.0}
    assert audit(Profile.PX4, {**PX4_DEFAULTS, "COM_OF_LOSS_T": 3.0}, system_id=1).ok  # within 3.5 s
    unknown = audit(Profile.PX4, {}, system_id=1)
    assert not unknown.ok and math.isinf(unknown.companion_death)  # unknown timeout: nothing proves a stop
