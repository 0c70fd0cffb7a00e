"""The scenarios and sweeps shipped inside the package (``visform/data``): found by name, listed, copied out.

``visform run paper_fig5`` takes a shipped scenario where no file of that name exists; ``visform list``
lists them; ``visform copy NAME`` writes one into the current folder to edit (a sweep with its base).
"""

from __future__ import annotations

import re
from importlib import resources
from pathlib import Path

from visform import scenario as scn
from visform.files import atomic_write

KINDS = ("scenarios", "sweeps")


def _dir(kind: str) -> Path:
    return Path(str(resources.files("visform") / "data" / kind))


def names(kind: str) -> list[str]:
    """The shipped names of a kind (``scenarios`` or ``sweeps``), sorted."""
    d = _dir(kind)
    return sorted(p.stem for p in d.glob("*.toml")) if d.is_dir() else []


def describe(path: Path) -> str:
    """The first comment line of a shipped file (its one-line description)."""
    for line in path.read_text().splitlines():
        if line.startswith("#"):
            return line.lstrip("# ").strip()
        if line.strip():
            break
    return ""


def listing() -> list[tuple[str, str, str]]:
    """``(kind, name, description)`` of every shipped file."""
    return [(kind[:-1], n, describe(_dir(kind) / f"{n}.toml")) for kind in KINDS for n in names(kind)]


def resolve(arg: str | Path, kind: str = "scenarios") -> Path:
    """``arg`` as a path: the file if it exists, else the shipped file of that name (``paper_fig5``), else
    a :class:`~visform.scenario.ScenarioError` naming what exists."""
    p = Path(arg)
    if p.exists() or p.suffix == ".toml" or len(p.parts) > 1:
        return p
    shipped = _dir(kind) / f"{p.name}.toml"
    if shipped.is_file():
        return shipped
    what = kind[:-1]
    hint = scn.did_you_mean(str(arg), names(kind))
    raise scn.ScenarioError([("", f"no {what} file {str(arg)!r} and no shipped {what} of that name{hint}; "
                              f"shipped: {', '.join(names(kind)) or '(none)'} (visform list)")])


def copy_out(name: str, dest: Path, *, overwrite: bool = False) -> list[Path]:
    """Write the shipped scenario or sweep ``name`` into folder ``dest``; a sweep comes with its base scenario,
    its ``base`` key rewritten to the copy. Refuses to overwrite an existing file unless ``overwrite``."""
    kind = next((k for k in KINDS if name in names(k)), None)
    if kind is None:
        hint = scn.did_you_mean(name, names("scenarios") + names("sweeps"))
        raise scn.ScenarioError([("", f"no shipped scenario or sweep named {name!r}{hint} (visform list)")])
    src = _dir(kind) / f"{name}.toml"
    files = {Path(dest) / src.name: src.read_text()}
    m = re.search(r'^calibration\s*=\s*"([^"/]+)"', files[Path(dest) / src.name], flags=re.M)
    if kind == "scenarios" and m:  # its camera calibration file, beside it
        files[Path(dest) / m.group(1)] = (src.parent / m.group(1)).read_text()
    if kind == "sweeps":
        text = files.pop(Path(dest) / src.name)
        m = re.search(r'^base\s*=\s*"([^"]+)"', text, flags=re.M)
        if m:
            base = (src.parent / m.group(1)).resolve()
            files[Path(dest) / base.name] = base.read_text()
            text = text[:m.start(1)] + base.name + text[m.end(1):]
        files[Path(dest) / src.name] = text
    clash = [p for p in files if p.exists()]
    if clash and not overwrite:
        raise scn.ScenarioError([("", f"{clash[0]} exists; remove it or pass --force")])
    for p, text in files.items():
        atomic_write(p, text)
    return list(files)
