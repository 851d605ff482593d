"""Phase 1's per-log batches (the scenario tags near every sample time in one pass, the
log's SampleBatch (waypoints, meta-actions, controls, the logged instruction and the
lead-vehicle candidates of every sample time at once), the ego state without the
lane and crosswalk queries no field reads, distances along the path a kind at a time) give the
very candidate rows and descriptions of the per-sample forms they replace."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

import drivecore.mapquery as mapquery
import drivevqa.describe as describe_mod
import drivevqa.generate as generate_mod
from drivecore.behavior import ego_state_now
from drivecore.behavior.batch import SampleBatch
from drivecore.schema import ScenarioTag
from drivecore.store import SceneStore
from drivevqa.generate import _tags_near_many, log_candidates
from tests.drivecore.test_behavior_batch import _distances_plain
from tests.drivevqa.helpers import store_of
from tests.drivevqa.test_describe_shared import _CONFIGS, _facts, _logs


def _tags_near(reader: Any, t_ns: int, window_ns: int = 500_000_000) -> list[str]:
    """The per-sample scan _tags_near_many replaced: every tag of the log per sample time."""
    return sorted({g.type for g in reader.tags if abs(int(g.t_ns) - t_ns) <= window_ns})


class _Tags:
    def __init__(self, tags: list[ScenarioTag]) -> None:
        self.tags = tags


def test_tags_near_many_equal_the_scan() -> None:
    tags = [
        ScenarioTag(1_000_000_000, "b"),
        ScenarioTag(1_000_000_000, "a"),
        ScenarioTag(1_500_000_000, "b"),  # exactly one window after the first
        ScenarioTag(3_200_000_001, "c", "x"),
        ScenarioTag(400_000_000, "d"),  # out of time order
        ScenarioTag(9_000_000_000, "a"),
    ]
    times = [0, 499_999_999, 500_000_000, 1_000_000_000, 2_000_000_000, 2_000_000_001, 2_700_000_001]
    times += [3_700_000_001, 3_700_000_002, 8_500_000_000, 10**12, -(10**9)]
    for tg in (tags, tags[:1], [], list(reversed(tags))):
        src = _Tags(tg)
        assert _tags_near_many(src, times) == [_tags_near(src, t) for t in times]
        assert _tags_near_many(src, times, window_ns=0) == [_tags_near(src, t, 0) for t in times]
    assert _tags_near_many(_Tags(tags), []) == []


def _per_sample(monkeypatch: pytest.MonkeyPatch) -> None:
    """Back to the per-sample forms: tags scanned per sample, lead agents interpolated per
    call, the full ego state, the distances one polygon at a time."""
    monkeypatch.setattr(generate_mod, "SampleBatch", lambda *a, **k: None)
    monkeypatch.setattr(
        generate_mod, "_tags_near_many", lambda reader, times: [_tags_near(reader, t) for t in times]
    )
    monkeypatch.setattr(describe_mod, "ego_state_now", lambda source, t_ns, **kw: ego_state_now(source, t_ns))
    monkeypatch.setattr(
        mapquery.MapIndex, "distances_along", lambda self, path, crosswalk=True: _distances_plain(self, path)
    )
    mapquery._CACHE.clear()


def _with_tags(logs: list[Any]) -> list[Any]:
    for lg in logs:
        t = lg.ego.t_ns
        lg.tags = [
            ScenarioTag(int(t[k]), ty, None)
            for k, ty in ((20, "stopping"), (25, "lead"), (60, "turn"), (61, "turn"))
        ]
    return logs


def test_candidates_and_descriptions_equal_the_per_sample_forms(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    logs = sorted(SceneStore(store_of(tmp_path, _with_tags(_logs()))), key=lambda r: r.log_id)
    made: list[SampleBatch] = []

    def recording(reader: Any, times: list[int]) -> SampleBatch:
        made.append(SampleBatch(reader, times))
        return made[-1]

    monkeypatch.setattr(generate_mod, "SampleBatch", recording)
    got = [(_facts(lg, c, batched=True), log_candidates(lg, c)) for c in _CONFIGS for lg in logs]
    # the batches were used: rows of them, their lead-vehicle candidates asked for
    assert sum(b.n for b in made) > 100 and any("lead_states" in b.__dict__ for b in made)
    _per_sample(monkeypatch)
    fresh = sorted(SceneStore(tmp_path / "store"), key=lambda r: r.log_id)
    ref = [(_facts(lg, c), log_candidates(lg, c)) for c in _CONFIGS for lg in fresh]
    assert [g[0] for g in got] == [r[0] for r in ref]
    assert [(g[1].rows, g[1].counts) for g in got] == [(r[1].rows, r[1].counts) for r in ref]
    rows = [row for g in got for row in g[1].rows]
    assert len(rows) > 150 and any(row["scenario_tags"] for row in rows)
    assert any(row["structured"].get("ego_state", {}).get("lead_gap_m") is not None for row in rows)
