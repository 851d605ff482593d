"""Phase 1's cheaper paths (shared ego windows, pre-split templates, one context per sample)
give the very descriptions and candidate rows of the plain forms they replace: per-call ego
windows and ``re.sub`` rendering. Logs with turns, lane changes, a stop-and-go with agents, no
map, an off-grid timeline; the default config, route instructions and padded windows."""

from __future__ import annotations

import importlib
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import drivecore.behavior.common as common
import drivecore.mapquery as mapquery
import drivevqa.describe as describe_mod
import drivevqa.generate as generate_mod
from drivecore.behavior.batch import SampleBatch
from drivecore.schema import Log, VectorMap
from drivecore.store import SceneStore
from drivevqa.describe import STRUCTURED_PARTS, TEXT_FIELDS, describe
from drivevqa.generate import DriveVQAConfig, log_candidates, sample_times_for
from drivevqa.templates import _FIELD, load_templates, render
from tests.drivecore.test_behavior_cache import _shifted
from tests.drivecore.test_features_logs import lane_change_log, straight_log, turn_log
from tests.drivevqa.helpers import store_of, with_cameras

_BEHAVIOUR = tuple(
    importlib.import_module(f"drivecore.behavior.{m}")
    for m in ("controls", "instructions", "meta_actions", "state", "waypoints")
)


def _render_plain(text: str, fields: dict[str, str]) -> str:
    def sub(m: re.Match[str]) -> str:
        key = m.group(1)
        if key not in fields:
            raise KeyError(f"template field {key!r} has no value")
        return fields[key]

    return _FIELD.sub(sub, text)


def _plain(monkeypatch: pytest.MonkeyPatch) -> None:
    """Back to the plain forms: a fresh window per call, ``re.sub`` rendering, no log batch."""
    for m in (*_BEHAVIOUR, describe_mod):
        monkeypatch.setattr(m, "window_view", common.ego_window)
    monkeypatch.setattr(generate_mod, "render", _render_plain)
    monkeypatch.setattr(generate_mod, "prefetch_lanes", lambda *a, **k: None)
    monkeypatch.setattr(generate_mod, "SampleBatch", lambda *a, **k: None)  # every fact per sample
    common._SHARED.clear()
    mapquery._CACHE.clear()  # fresh map indexes: every current lane from its own query


def _logs() -> list[Log]:
    agents = [
        {"x0": 25.0, "y0": 0.0, "vx": 9.0, "id": "lead"},
        {"x0": 10.0, "y0": 3.5, "vx": 11.0, "id": "beside"},
    ]
    nomap = straight_log(n_steps=140, log_id="nomap")
    nomap.map = VectorMap()
    shifted = _shifted(straight_log(n_steps=140, log_id="shifted"), 37_000_000)
    logs = [
        turn_log("left", n_steps=160),
        turn_log("right", n_steps=160, steering=True),
        lane_change_log("left", n_steps=150),
        straight_log(
            speed=lambda t: np.clip(np.abs(t - 5.0) * 2.0 - 1.0, 0.0, 12.0),
            n_steps=150,
            agents=agents,
            log_id="stopgo",
        ),
        nomap,
        shifted,
    ]
    return [with_cameras(lg, every=5) for lg in logs]


def _facts(log: Any, cfg: DriveVQAConfig, batched: bool = False) -> list[Any]:
    """Every fact of every sample's description (``batched``: with the log's SampleBatch)."""
    out = []
    times = sample_times_for(log, cfg)
    batch = SampleBatch(log, times) if batched else None
    for t in times:
        d = describe(log, t, cfg.instruction_source, batch)
        text = {k: d.text[k] for k in TEXT_FIELDS if k in d.text}
        structured = {k: d.structured[k] for k in STRUCTURED_PARTS}
        assert d.instruction_source_used == str(d.ins.source)  # without computing them, the same
        assert (d.lane is None) == (d._lane_id is None)
        out.append(
            json.dumps(
                [t, text, structured, sorted(d.incomplete), d.meta_key, d.speed_mps, d.exact_future],
                sort_keys=True,
            )
        )
    return out


_CONFIGS = [
    DriveVQAConfig(stride_s=0.7),
    DriveVQAConfig(stride_s=0.9, instruction_source="route", tasks_per_sample=8),
    DriveVQAConfig(stride_s=0.6, allow_padding=True, tasks_per_sample=5, seed=3),
]


def test_descriptions_and_candidates_equal_the_plain_forms(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    logs = sorted(SceneStore(store_of(tmp_path, _logs())), key=lambda r: r.log_id)
    got = [(_facts(lg, c, batched=True), log_candidates(lg, c)) for c in _CONFIGS for lg in logs]
    _plain(monkeypatch)
    ref = [(_facts(lg, c), log_candidates(lg, c)) for c in _CONFIGS for lg in logs]
    assert [g[0] for g in got] == [r[0] for r in ref]
    assert [(g[1].rows, g[1].counts) for g in got] == [(r[1].rows, r[1].counts) for r in ref]
    n_rows = sum(len(g[1].rows) for g in got)
    padded = sum(g[1].counts.get("samples_padded", 0) for g in got)
    assert n_rows > 150 and padded > 0 and sum(len(g[0]) for g in got) > 150


def test_render_equals_re_sub() -> None:
    ts = load_templates()
    texts = [ts.context, *(q for t in ts.templates for q in (*t.questions, t.answer))]
    fields = {k: f"<{k}>" for q in texts for k in _FIELD.findall(q)}
    fields["context"] = "ctx {x} {"
    for q in texts:
        assert render(q, fields) == _render_plain(q, fields)
    for text in ("", "plain", "{a}{b}", "{a} and {a}", "x{a}y{b}z", "{ a}", "{a-b}", "{{a}}"):
        f = {"a": "1", "b": "{a}"}
        assert render(text, f) == _render_plain(text, f)
    with pytest.raises(KeyError, match="'missing'"):
        render("a {missing} b", {})
