"""Data cards: HF front matter, datasheet sections with the real numbers, determinism."""

from __future__ import annotations

import re
from collections import Counter
from pathlib import Path

import pytest
import yaml

from drivecore.cards import dataset_statistics, render_card, write_card
from drivecore.shards import open_dataset, read_manifest
from tests.drivecore.test_shards_fixtures import write_toy

SECTIONS = [
    "Motivation",
    "Composition",
    "Collection process",
    "Preprocessing, cleaning and labelling",
    "Uses",
    "Distribution",
    "Maintenance",
]


@pytest.fixture(scope="module")
def toy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("card") / "ds"
    write_toy(
        out,
        card={
            "license": "CC-BY-NC-SA-4.0",
            "sources": [
                {"name": "synthetic-town", "license": "Apache-2.0", "url": "https://example.org/town"}
            ],
            "statistics": {"text-only prior accuracy": 0.412},
        },
    )
    return out


def _front(text: str) -> dict:
    assert text.startswith("---\n")
    return yaml.safe_load(text.split("---\n")[1])


def test_front_matter(toy: Path) -> None:
    fm = _front((toy / "README.md").read_text())
    assert fm["license"] == "cc-by-nc-sa-4.0"
    assert fm["annotations_creators"] == ["machine-generated"]
    assert fm["task_categories"] == ["visual-question-answering"]
    assert fm["size_categories"] == ["n<1K"]
    assert fm["source_datasets"] == ["synthetic-town"]
    files = fm["configs"][0]["data_files"]
    m = read_manifest(toy)
    assert {f["split"] for f in files} == {s for s, n in m["counts"]["samples"].items() if n}
    for f in files:  # every pattern matches exactly the split's shards
        assert sorted(p.name for p in toy.glob(f["path"])) == sorted(
            r["path"] for r in m["shards"] if r["split"] == f["split"]
        )


def test_sections_and_real_numbers(toy: Path) -> None:
    text = (toy / "README.md").read_text()
    heads = re.findall(r"^## (.+)$", text, flags=re.M)
    assert heads[: len(SECTIONS)] == SECTIONS
    m = read_manifest(toy)
    for split, n in m["counts"]["samples"].items():
        logs = m["counts"]["logs"][split]
        assert re.search(rf"^\| {split} \| {n} \| [0-9.]+% \| {logs} \|$", text, flags=re.M), split
    assert "| total | 48 | 100.0% | 8 |" in text
    rows = list(open_dataset(toy))
    tasks = Counter(r["task"] for r in rows)
    for task, n in tasks.items():
        assert re.search(rf"^\| {task} \|( \d+ \|)+ {n} \|$", text, flags=re.M)
    speed = Counter(r["answer"] for r in rows if r["task"] == "speed")
    top_answer, top_n = sorted(speed.items(), key=lambda kv: (-kv[1], kv[0]))[0]
    assert f"| {top_answer} | {top_n} |" in text
    assert "Scene complexity" in text
    grades = Counter(r["complexity_grade"] for r in rows if r["split"] == "train")
    stats = dataset_statistics(toy)
    assert stats["complexity"]["train"] == {str(g): n for g, n in sorted(grades.items())}
    assert "| synthetic-town | Apache-2.0 | https://example.org/town |" in text
    assert "text-only prior accuracy" in text and "0.412" in text
    assert "seed: 7" in text  # the generator config
    assert m["config_hash"] in text
    assert not re.search(r"\d{4}-\d{2}-\d{2}[T ]\d{2}:\d{2}", text)  # no timestamps


def test_render_is_deterministic_and_takes_extra_sections(toy: Path, tmp_path: Path) -> None:
    first = (toy / "README.md").read_text()
    assert render_card(toy) == first
    text = render_card(toy, extra_sections={"Baselines": {"text-only prior": "41.2%"}, "Notes": ["a", "b"]})
    assert "## Baselines" in text and "| text-only prior | 41.2% |" in text and "- a\n- b" in text
    path = write_card(toy, tmp_path / "data_cards")
    assert path == tmp_path / "data_cards" / "toy" / "0.1.0.md"
    assert path.read_text() == render_card(toy)
    render_card(toy)  # restore
    assert (toy / "README.md").read_text() == first


def test_cli_card_and_size_categories(toy: Path, tmp_path: Path) -> None:
    from drivecore.cards.render import _size_category
    from drivecore.shards import shards_main

    assert shards_main(["card", str(toy), "--cards-root", str(tmp_path), "--quiet"]) == 0
    assert (tmp_path / "toy" / "0.1.0.md").read_text() == (toy / "README.md").read_text()
    assert [_size_category(n) for n in (999, 1000, 54_321, 2_000_000)] == [
        "n<1K",
        "1K<n<10K",
        "10K<n<100K",
        "1M<n<10M",
    ]


def test_the_card_from_the_writers_counts_equals_one_read_from_the_shards(tmp_path: Path) -> None:
    """Finalize renders the card from what the merge counted (the shards' answers and grades,
    the markers' image cameras); rendering it again from the files gives the same text, also
    when the markers come from a writer that did not list cameras (counted from the files)."""
    import json

    from drivecore.cards import render_card_from_manifest
    from drivecore.shards.layout import PARTS_DIR
    from tests.drivecore.test_shards_fixtures import log_content, make_writer

    out = tmp_path / "ds"
    write_toy(out, shard_rows=3)  # several shards per split, so the counts are summed
    written = (out / "README.md").read_text()
    m = read_manifest(out)
    assert render_card_from_manifest(out, m) == written
    stats = dataset_statistics(out, m)
    assert sum(stats["images_per_camera"].values()) == m["counts"]["images"] > 0
    assert sum(sum(v.values()) for v in stats["answers"].values()) == m["counts"]["total"]

    # markers without their images' cameras (an older writer): the card counts the files
    old = tmp_path / "old"
    w = make_writer(old, shard_rows=3)
    for i in range(8):
        images, rows = log_content(i)
        w.add_log(f"log-{i:03d}", rows, images)
    markers = sorted((old / PARTS_DIR / "logs").glob("*.json"))
    assert len(markers) == 8
    for p in markers:
        marker = json.loads(p.read_text())
        marker.pop("image_cameras")
        p.write_text(json.dumps(marker))
    w.finalize()
    assert (old / "README.md").read_text() == written
