"""A log's :class:`SampleBatch` answers every behaviour question bit for bit as the per-sample
function does (the route instruction and the ego state from its poses too): on and off the grid, near the log's ends (padding), without a map, with measured
and derived controls, a centre-referenced ego and vectorised numpy primitives checked against
their 1-D forms."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import drivecore.behavior.batch as batch_mod
import drivecore.behavior.common as common
import drivecore.behavior.state as state_mod
from drivecore.behavior import (
    LeadStates,
    control_signals,
    ego_state_now,
    future_waypoints,
    gt_instructions,
    history_waypoints,
    lead_candidates,
    meta_actions,
    route_instructions,
)
from drivecore.behavior.batch import SampleBatch
from drivecore.behavior.common import window_view
from drivecore.behavior.controls import indicator_config
from drivecore.behavior.meta_actions import MetaActionConfig
from drivecore.schema import AgentType, Log
from tests.drivecore.test_behavior_batch import _center_log
from tests.drivecore.test_behavior_cache import _shifted, _times
from tests.drivecore.test_behavior_shared import _bits, _logs, _valid_now
from tests.drivecore.test_features_logs import straight_log


def _measured(log: Log) -> Log:
    """Pedals and the turn indicator recorded (the indicator changing along the log)."""
    n = len(log.ego)
    ego = dataclasses.replace(
        log.ego,
        throttle=np.linspace(0.0, 1.0, n),
        brake=np.linspace(1.0, 0.0, n),
        turn_indicator=(np.arange(n) // 17 % 3).astype(np.int8),
    )
    return dataclasses.replace(
        log, ego=ego, meta=dataclasses.replace(log.meta, log_id=log.meta.log_id + "-m")
    )


def _still(log: Log) -> Log:
    """No velocities or accelerations recorded (derived from the trajectory)."""
    z = np.zeros(len(log.ego))
    ego = dataclasses.replace(log.ego, vx_mps=z, vy_mps=z, ax_mps2=z, ay_mps2=z)
    return dataclasses.replace(
        log, ego=ego, meta=dataclasses.replace(log.meta, log_id=log.meta.log_id + "-v")
    )


def _all_logs() -> list[Log]:
    base = _logs()
    return [
        *base,
        _measured(base[0]),
        _measured(base[4]),
        _still(base[1]),
        _still(base[2]),
        _center_log(base[3]),
    ]


def _sample_grid(log: Log) -> list[int]:
    """A build's sample times: every second of the log, plus a few off the 100 ms grid."""
    t = log.ego.t_ns
    return list(range(int(t[0]), int(t[-1]) + 1, 1_000_000_000)) + _times(log)


def test_every_answer_equals_the_per_sample_function() -> None:
    n_rows = n_fallback = 0
    indicator = MetaActionConfig(speed_horizon_s=4.0, direction_horizon_s=4.0, lane_change_horizon_s=4.0)
    for log in _all_logs():
        times = _sample_grid(log)
        common._GRIDS.clear()  # the batch makes its grid (the per-sample functions reuse it)
        common._SHARED.clear()
        batch = SampleBatch(log, times)
        for t in [*times, times[0] + 1]:
            if not _valid_now(log, t):
                for f in (
                    batch.future_waypoints,
                    batch.meta_actions,
                    batch.control_signals,
                    batch.gt_instructions,
                ):
                    with pytest.raises(ValueError, match="no ego state"):
                        f(t)
                continue
            in_batch = batch.row(t) is not None
            n_rows += in_batch
            n_fallback += not in_batch
            assert _bits(batch.future_waypoints(t)) == _bits(future_waypoints(log, t))
            assert _bits(batch.history_waypoints(t)) == _bits(history_waypoints(log, t))
            assert _bits(batch.meta_actions(t)) == _bits(meta_actions(log, t))
            assert _bits(batch.meta_actions(t, indicator)) == _bits(meta_actions(log, t, indicator))
            assert _bits(batch.meta_actions(t, indicator_config())) == _bits(
                meta_actions(log, t, indicator_config())
            )
            assert _bits(batch.control_signals(t)) == _bits(control_signals(log, t))
            assert _bits(batch.gt_instructions(t)) == _bits(gt_instructions(log, t))
            assert _bits(batch.route_instructions(t)) == _bits(route_instructions(log, t))
            assert _bits(batch.ego_state_now(t)) == _bits(ego_state_now(log, t))
            assert _bits(batch.ego_state_now(t, lane=False, crosswalk=False)) == _bits(
                ego_state_now(log, t, lane=False, crosswalk=False)
            )
            pose = batch.pose(t)
            assert pose is None or _bits(pose) == _bits(
                tuple(vars(window_view(log, t, 0.0, 0.0).pose).values())
            )
            motion = batch.motion(t)
            if in_batch:
                st = ego_state_now(log, t, lane=False, crosswalk=False)
                assert motion is not None
                assert _bits(motion) == _bits((st.speed_mps, st.accel_mps2, st.yaw_rate_radps))
            else:
                assert motion is None
    # most sample times come from the batch; padded and off-grid ones per sample
    assert n_rows > 200 and n_fallback > 20


def test_an_empty_or_single_time_batch_answers_per_sample(monkeypatch: pytest.MonkeyPatch) -> None:
    log = straight_log(n_steps=120)
    t = int(log.ego.t_ns[0]) + 3_000_000_000
    calls: list[str] = []

    def counted(name: str):  # the batch module's per-sample function, counting its calls
        f = getattr(batch_mod, name)

        def wrapper(*args, **kw):
            calls.append(name)
            return f(*args, **kw)

        return wrapper

    for name in ("meta_actions", "control_signals", "gt_instructions", "future_waypoints"):
        monkeypatch.setattr(batch_mod, name, counted(name))
    for times in ([], [t]):
        batch = SampleBatch(log, times)
        assert batch.row(t) is None and batch.n == 0 and batch.motion(t) is None
        calls.clear()
        batch.meta_actions(t), batch.control_signals(t), batch.gt_instructions(t), batch.future_waypoints(t)
        # each answer came from its per-sample function (the batch has no row for t)
        assert calls == ["meta_actions", "control_signals", "gt_instructions", "future_waypoints"]
    # and a batch of two times on one grid answers both itself, calling none of them
    batch = SampleBatch(log, [t, t + 1_000_000_000])
    calls.clear()
    assert batch.row(t) is not None
    batch.meta_actions(t), batch.control_signals(t), batch.gt_instructions(t), batch.future_waypoints(t)
    assert calls == []


def test_lead_states_equal_the_single_time_candidates(monkeypatch: pytest.MonkeyPatch) -> None:
    logs = [lg for lg in _logs() if len(lg.agents)]
    assert logs
    interpolations = []
    real_states_at = state_mod.agent_states_at

    def counted(*args, **kw):
        interpolations.append(len(args[1]))
        return real_states_at(*args, **kw)

    monkeypatch.setattr(state_mod, "agent_states_at", counted)
    for log in logs:
        times = [t for t in _times(log) if _valid_now(log, t)]
        interpolations.clear()
        states = LeadStates(log.agents, times[::2])  # every other time: the rest alone
        assert interpolations == [len(set(times[::2]))]  # the batch's times in one interpolation
        for k, t in enumerate(times):
            interpolations.clear()
            got = states.at(t)
            # a time of the batch reads its column; any other is interpolated alone (the
            # fallback, with the lead rows found once), and both equal the single-time call
            assert interpolations == ([] if k % 2 == 0 else [1])
            assert _bits(got) == _bits(lead_candidates(log.agents, t))
        batch = SampleBatch(log, times)
        for t in times:
            ref = ego_state_now(log, t)
            assert _bits(ego_state_now(log, t, lead_states=batch.lead_states)) == _bits(ref)
    none = _shifted(straight_log(n_steps=80, log_id="none"), 0)
    assert len(none.agents) == 0
    interpolations.clear()
    states = LeadStates(none.agents, _times(none))
    assert states.at(int(none.ego.t_ns[40])) is None and states.at(int(none.ego.t_ns[40]) + 1) is None
    assert interpolations == []  # no agent: nothing is interpolated
    walkers = [{"x0": 20.0, "y0": 0.0, "vx": 1.0, "type": AgentType.PEDESTRIAN}]
    peds = straight_log(n_steps=80, agents=walkers, log_id="peds")
    t = int(peds.ego.t_ns[40])
    states = LeadStates(peds.agents, [t])
    assert len(peds.agents) == 1 and lead_candidates(peds.agents, t) is None
    assert states.at(t) is None and states.at(t + 1) is None
    assert interpolations == []  # agents but none of a lead type: nothing is interpolated


def test_row_sums_and_elementwise_functions_equal_their_1d_forms() -> None:
    """The numpy properties the batch relies on (checked here so a numpy change shows)."""
    rng = np.random.default_rng(7)
    for n in (1, 2, 4, 5, 7, 8, 9, 16, 80, 81, 129, 300):
        a = rng.normal(0, 1, (33, n + 3)) * 10.0 ** rng.integers(-3, 4, (33, n + 3))
        rows = a[:, 2 : 2 + n]
        assert _bits(rows.sum(axis=1).tolist()) == _bits([float(np.sum(r.copy())) for r in rows])
    x, y = rng.normal(0, 50, (2, 40, 25))
    for f in (np.cos, np.sin, np.arctan):
        assert _bits(f(x)) == _bits(np.array([[f(v) for v in r] for r in x.tolist()]))
    assert _bits(np.hypot(x, y)) == _bits(
        np.array([[np.hypot(u, v) for u, v in zip(r, s)] for r, s in zip(x.tolist(), y.tolist())])
    )
