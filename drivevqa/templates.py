"""Question templates as data (YAML): loading and validation."""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import yaml

from drivecore.errors import ConfigError
from drivecore.hashing import sha256_hex

DEFAULT_TEMPLATES = Path(__file__).parent / "templates" / "default.yaml"
PAIR_TYPES = (
    "instruction->trajectory",
    "trajectory->instruction",
    "instruction->controls",
    "controls->instruction",
    "trajectory->controls",
    "controls->trajectory",
)
TASKS = (*PAIR_TYPES, "meta-action", "ego-state")
ANSWER_FORMATS = ("waypoints", "instruction", "controls", "choice", "number", "text")
_FIELD = re.compile(r"{(\w+)}")


@dataclass(frozen=True)
class Template:
    id: str
    pair: str
    needs: tuple[str, ...]
    answer_format: str
    questions: tuple[str, ...]
    answer: str
    map_required: bool = False
    choices: tuple[str, ...] = ()


@dataclass(frozen=True)
class TemplateSet:
    version: str
    context: str
    templates: tuple[Template, ...]
    sha256: str

    def by_id(self, tid: str) -> Template:
        for t in self.templates:
            if t.id == tid:
                return t
        raise KeyError(tid)


_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
_CACHE: dict[tuple[str, str], TemplateSet] = {}


def load_templates(path: str | Path | None = None) -> TemplateSet:
    """Load and validate a template file (parsed once per process and file content); errors
    name the file and the template."""
    p = Path(path) if path else DEFAULT_TEMPLATES
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{p}: template file not found") from None
    key = (str(p), sha256_hex(text))
    if key not in _CACHE:
        _CACHE[key] = _parse(p, text)
    return _CACHE[key]


def _parse(p: Path, text: str) -> TemplateSet:
    try:
        data = yaml.load(text, Loader=_LOADER)
    except yaml.YAMLError as e:
        raise ConfigError(f"{p}: invalid YAML: {e}") from None
    if not isinstance(data, dict) or "templates" not in data:
        raise ConfigError(f"{p}: expected a mapping with a 'templates' list")
    out = []
    seen: set[str] = set()
    for i, t in enumerate(data["templates"]):
        where = f"{p}: template #{i} ({t.get('id', '?') if isinstance(t, dict) else '?'})"
        if not isinstance(t, dict):
            raise ConfigError(f"{where}: expected a mapping")
        missing = [k for k in ("id", "pair", "needs", "answer_format", "questions", "answer") if k not in t]
        if missing:
            raise ConfigError(f"{where}: missing keys {missing}")
        if t["id"] in seen:
            raise ConfigError(f"{where}: duplicate template id")
        seen.add(t["id"])
        if t["pair"] not in TASKS:
            raise ConfigError(f"{where}: pair {t['pair']!r} is not one of {TASKS}")
        if t["answer_format"] not in ANSWER_FORMATS:
            raise ConfigError(f"{where}: answer_format {t['answer_format']!r} is not one of {ANSWER_FORMATS}")
        qs = tuple(str(q) for q in t["questions"])
        if not qs:
            raise ConfigError(f"{where}: needs at least one question paraphrase")
        out.append(
            Template(
                id=str(t["id"]),
                pair=str(t["pair"]),
                needs=tuple(str(n) for n in t["needs"]),
                answer_format=str(t["answer_format"]),
                questions=qs,
                answer=str(t["answer"]),
                map_required=bool(t.get("map", False)),
                choices=tuple(str(c) for c in t.get("choices", ())),
            )
        )
    return TemplateSet(
        str(data.get("version", "0")), str(data.get("context", "")), tuple(out), sha256_hex(text)
    )


_PARTS: dict[str, tuple[str, ...]] = {}


def _parts(text: str) -> tuple[str, ...]:
    """``text`` split at its placeholders: literal, name, literal, ..., literal (the matches
    ``_FIELD.sub`` replaces, left to right); cached per text (a template set has a few dozen)."""
    got = _PARTS.get(text)
    if got is None:
        got = tuple(_FIELD.split(text))
        if len(_PARTS) < 4096:
            _PARTS[text] = got
    return got


def render(text: str, fields: dict[str, str]) -> str:
    """Fill ``{name}`` placeholders; a missing field is a bug in the template set."""
    parts = _parts(text)
    if len(parts) == 1:
        return text
    out = [parts[0]]
    for k in range(1, len(parts), 2):
        key = parts[k]
        try:
            out.append(fields[key])
        except KeyError:
            if key in fields:
                raise  # the field exists but computing it failed: that error, as it was
            raise KeyError(f"template field {key!r} has no value") from None
        out.append(parts[k + 1])
    return "".join(out)
