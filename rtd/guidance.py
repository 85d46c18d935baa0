"""What the robot is doing, and the command that gets it out of there (issue 13: "say what is
happening"): the `notices` of `status`, and the fix named in a refusal. Plain Python on the values the
status snapshot already holds; every fix is a command line that can be typed as shown.
"""

from __future__ import annotations

from typing import Any


def hmi(command: str, endpoint_option: str = "") -> str:
    """The CLI line of an HMI command against this daemon (`endpoint_option`: ' --endpoint EP' when
    the daemon is not on the default endpoint)."""
    return f"itbot hmi {command}{endpoint_option}"


def mode_fix(cmd: str, mode: str, ep: str = "") -> str:
    """How to get from `mode` to a mode where `cmd` is accepted: the command lines, in order."""
    if mode in ("FAULT", "ESTOP"):
        then = "" if cmd in ("enable", "reset") else f", then {hmi('enable', ep)}"
        return f"first: {hmi('reset', ep)}{then}"
    if cmd == "enable":
        if mode in ("RUNNING", "STOPPING"):
            return f"it is enabled already (a task runs: {hmi('stop', ep)})"
        if mode == "FREE_DRIVE":
            return f"it is enabled already (free-drive: {hmi('free-drive off', ep)})"
        return "it is enabled already"
    if cmd == "reset":
        return "there is nothing to reset"
    if cmd == "disable" and mode in ("RUNNING", "STOPPING"):
        return f"first: {hmi('stop', ep)}"
    if mode == "IDLE":
        return f"first: {hmi('enable', ep)}"
    if mode == "RUNNING":
        return f"wait for the task to end, or {hmi('stop', ep)}"
    if mode == "STOPPING":
        return "wait: the arm is stopping (a fraction of a second)"
    if mode == "FREE_DRIVE":
        return f"first: {hmi('free-drive off', ep)}"
    return f"see: {hmi('status', ep)}"


def _notice(what: str, fix: str, level: str = "info") -> dict[str, str]:
    return {"level": level, "what": what, "fix": fix}


def _fault_notice(fault: dict[str, Any], ep: str) -> dict[str, str]:
    if not fault.get("holding"):
        how = "torque off, the brakes hold the arm"
    elif fault.get("category") == 1:
        how = "stopping smoothly, then the brakes, then torque off (Category 1)"
    else:
        how = "holding with torque (Category 2, hold_faults)"
    return _notice(f"FAULT {fault.get('message', '')}: {how}", hmi("reset", ep), "alarm")


def _mode_notice(st: dict[str, Any], ep: str) -> dict[str, str] | None:
    """The notice of the mode itself (IDLE, ENABLED, a task, free-drive)."""
    mode = st.get("mode")
    brake = (st.get("brake") or {}).get("state")
    if mode == "IDLE":
        held = "the holding brakes hold the arm" if brake == "engaged" else f"the brakes are {brake}"
        return _notice(f"IDLE: drives off, {held}", hmi("enable", ep))
    if mode == "ENABLED":
        if brake == "releasing":
            return _notice("ENABLED: the drives hold the arm; the brakes are opening", "wait a moment")
        return _notice("ENABLED: holding position, brakes open",
                       f"{hmi('run simple', ep)} (tasks: {hmi('tasks', ep)}), {hmi('home', ep)}, or "
                       f"{hmi('disable', ep)}")
    if mode == "RUNNING":
        task, phase = st.get("task"), st.get("task_phase")
        if phase == "approach":
            return _notice(f"RUNNING {task}: approach from where the arm was to the task's first point",
                           f"wait, or {hmi('stop', ep)}")
        return _notice(f"RUNNING {task}" + (f" ({phase})" if phase else ""), f"wait, or {hmi('stop', ep)}")
    if mode == "STOPPING":
        return _notice("STOPPING: a smooth stop, then holding", "wait")
    if mode == "FREE_DRIVE":
        return _notice("FREE-DRIVE: gravity compensated, move the handle by hand (speed and workspace "
                       "limits still enforced)", hmi("free-drive off", ep))
    return None


def notices(st: dict[str, Any], ep: str = "", can_reposition: bool = False) -> list[dict[str, str]]:
    """What a status says, most important first: each {level: info | warn | alarm, what, fix}."""
    mode = st.get("mode")
    arm = st.get("arm") or {}
    outside = arm.get("outside") or []
    recovery = (st.get("recovery") or {}).get("active")
    out: list[dict[str, str]] = []
    if mode == "ESTOP":
        out.append(_notice("E-STOP: torque off, the holding brakes hold the arm", hmi("reset", ep), "alarm"))
    elif mode == "FAULT":
        out.append(_fault_notice(st.get("fault") or {}, ep))
    if mode == "IDLE" and not st.get("estimator_ready", True):
        out.append(_notice("starting: the estimator needs 0.1 s of fresh samples",
                           f"wait, then {hmi('enable', ep)}"))
    back = f"{hmi('enable --recovery', ep)}, then {hmi('home', ep)}"
    if can_reposition:
        back += f" (simulation: {hmi('reset --pose rest', ep)})"
    for o in outside:
        what = f"joint {o['joint']} at {o['value']:+.4f} rad, beyond its soft limit {o['limit']:+.4f} rad"
        if mode == "IDLE":
            out.append(_notice(f"{what}: enable is refused", back, "warn"))
        elif recovery:
            out.append(_notice(f"{what}: recovery mode, motion back only", hmi("home", ep), "warn"))
    if recovery and not outside:
        out.append(_notice("recovery mode: only motion back towards the soft limits", hmi("home", ep),
                           "warn"))
    if not outside and arm.get("inside_workspace") is False and mode in ("IDLE", "ENABLED"):
        x, y = arm["x"]
        fix = hmi("home", ep) if mode == "ENABLED" else f"{hmi('enable', ep)}, then {hmi('home', ep)}"
        out.append(_notice(f"the handle at ({x:+.3f}, {y:+.3f}) m is outside the workspace box; a task "
                           "starts with an approach back into it", fix, "warn"))
    if not (mode == "IDLE" and outside):
        notice = _mode_notice(st, ep)
        if notice is not None:
            out.append(notice)
    return out
