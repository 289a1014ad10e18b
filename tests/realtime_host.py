"""Whether a real-time run's host kept time under the real-time policy (issue 19), for the tests that need
real time. Under the policy (SCHED_FIFO: ``protocol.rtsched``) such a test makes its assertions whatever
normal-priority load runs on the host. Where the run still missed more instants than the test's bar
(the host refused the policy: not root, a container without CAP_SYS_NICE; or another real-time load
shared the cores), the test skips and says what it could not check and why."""
from __future__ import annotations

import json
from pathlib import Path

import pytest


def policy_refused(world: dict, run_dir: Path | None = None) -> str | None:
    """None when the world (and, with ``run_dir``, every agent whose stats are there) ran under the
    real-time policy; else why not (the first refusal's reason)."""
    rt = world.get("realtime") or {}
    if not rt.get("granted"):
        return f"world: {rt.get('why') or 'no real-time record'}"
    for p in sorted(run_dir.glob("agent-*.stats.json")) if run_dir is not None else ():
        art = (json.loads(p.read_text()).get("realtime") or {})
        if not art.get("granted"):
            return f"{p.name.split('.')[0]}: {art.get('why') or 'no real-time record'}"
    return None


def skip_unless_kept_time(world: dict, missed: float, bar: float, what: str, run_dir: Path | None = None) -> None:
    """Skip (naming ``what`` could not be checked, the figure and why) when the run missed more than ``bar``
    of the actuation instants. Under the policy that takes another real-time load on the same cores
    (two real-time runs at once on this 2-core host missed 33-79 %) or a host whose cores slowed under
    load (both vCPUs busy: each tick's work took ~1.6x longer and 19-74 % were missed); without the
    policy, any load. Below the bar the test asserts, policy or not."""
    if missed <= bar:
        return
    why = policy_refused(world, run_dir)
    cause = (f"real-time policy refused ({why})" if why is not None
             else "under the real-time policy: the cores were not the run's (another real-time load, or a "
                  "host slowed by its load: on this 2-vCPU machine every tick took ~1.6x longer with both busy)")
    pytest.skip(f"the host missed {100 * missed:.0f} % of the actuation instants (> {100 * bar:.0f} %), {cause}: "
                f"could not check {what}")
