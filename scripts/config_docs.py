"""Writes docs/configuration.md from the config schema (`core.config.Config`): every key with its
type, default, the stage a change redoes, and its description.

    .venv/bin/python scripts/config_docs.py           # rewrite docs/configuration.md
    .venv/bin/python scripts/config_docs.py --check   # exit 1 if the committed file is stale"""

from __future__ import annotations

import sys
import typing
from pathlib import Path

import annotated_types as at
from pydantic import BaseModel
from pydantic_core import PydanticUndefined

from core.config import Config, stage_of

OUT = Path(__file__).resolve().parent.parent / "docs" / "configuration.md"

REDOES = {
    "plan": "plan, every block, merge",
    "train": "every block, merge",
    "merge": "merge",
    "iterations": "continues blocks (lower: refused)",
    None: "nothing",
}
# the plan hashes the inputs' content, not their paths: moving the data keeps the work
CONTENT = "plan, every block, merge, when the content changes (not when the folder moves)"
REDOES_KEY = {"scene.colmap": CONTENT, "scene.images": CONTENT}

HEAD = """# Configuration

Every key of a scene YAML, generated from the schema in `core/config.py` by
`scripts/config_docs.py` (a test fails when this file is stale). Paths are relative to the YAML
file; unknown keys are errors. `--set key.path=value` on `run`, `plan` and `submit` overrides one
key (the value is YAML, checked by the same schema). A run saves the resolved config as
`RUN_DIR/config.yaml`.

*Redoes* says what a change to a finished run redoes: `run` refuses such a change and lists it,
`--replan` accepts it (the replaced outputs move to `RUN_DIR/superseded/`), `--fresh` starts a new
folder. "nothing" means the setting changes where or how fast the work runs, not its result.
"""


def type_name(t) -> str:
    """A readable name for a field's annotation."""
    origin, args = typing.get_origin(t), typing.get_args(t)
    if origin is typing.Literal:
        return " \\| ".join(repr(a) if not isinstance(a, str) else f"`{a}`" for a in args)
    if origin is typing.Union:
        parts = [type_name(a) for a in args if a is not type(None)]
        return " \\| ".join(parts) + (" \\| null" if type(None) in args else "")
    if origin is tuple:
        return "[" + ", ".join(type_name(a) for a in args) + "]"
    if origin is list:
        return f"list of {type_name(args[0])}"
    if origin is typing.Annotated:
        return type_name(args[0])
    return {int: "int", float: "float", str: "str", bool: "bool", Path: "path"}.get(t, getattr(t, "__name__", str(t)))


def bounds(metadata) -> str:
    marks = {at.Gt: ("gt", ">"), at.Ge: ("ge", ">="), at.Lt: ("lt", "<"), at.Le: ("le", "<=")}
    out = []
    for m in metadata:
        for cls, (attr, sign) in marks.items():
            if isinstance(m, cls):
                out.append(f"{sign} {getattr(m, attr)}")
    return ", ".join(out)


def default_text(f) -> str:
    if f.default is PydanticUndefined:
        return "required"
    d = f.default
    if isinstance(d, BaseModel):
        return ""
    if d is None:
        return "null"
    if isinstance(d, tuple):
        return "[" + ", ".join(map(str, d)) + "]"
    if isinstance(d, bool):
        return str(d).lower()
    return str(d)


def rows(model: type[BaseModel], prefix: str = ""):
    for name, f in model.model_fields.items():
        key = prefix + name
        t = f.annotation
        if isinstance(t, type) and issubclass(t, BaseModel):
            yield key, None, f
            yield from rows(t, key + ".")
        else:
            yield key, t, f


def render() -> str:
    out = [HEAD]
    sections = [(k, f) for k, t, f in rows(Config) if t is None]
    top = [(k, t, f) for k, t, f in rows(Config) if t is not None and "." not in k]
    for sec, sf in sections:
        out.append(f"\n## `{sec}`\n\n{sf.description[0].upper() + sf.description[1:]}.\n")
        out.append("| key | type | default | redoes | description |\n| --- | --- | --- | --- | --- |")
        for k, t, f in rows(Config):
            if t is not None and k.startswith(sec + "."):
                out.append(row(k, t, f))
    out.append("\n## Top level\n\n| key | type | default | redoes | description |\n| --- | --- | --- | --- | --- |")
    out.extend(row(k, t, f) for k, t, f in top)
    return "\n".join(out) + "\n"


def row(k: str, t, f) -> str:
    ty = type_name(t)
    b = bounds(f.metadata)
    if b:
        ty += f" ({b})"
    desc = (f.description or "").replace("|", "\\|")
    redoes = REDOES_KEY.get(k, REDOES[stage_of(k)])
    return f"| `{k}` | {ty} | `{default_text(f)}` | {redoes} | {desc} |"


def main(argv: list[str]) -> int:
    text = render()
    if "--check" in argv:
        if not OUT.is_file() or OUT.read_text() != text:
            print(f"{OUT} is stale: run `python scripts/config_docs.py`", file=sys.stderr)
            return 1
        return 0
    OUT.write_text(text)
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
