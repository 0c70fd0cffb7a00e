"""``visform certify``'s numbers and ``--suggest`` (docs/certified.md, section 4): each breaking bound's value at
which the proof holds, found by bisection on the proof, and a block that certifies.

The printed numbers are checked by independent proofs: the scenario file loaded again with the printed value set
(``--set``, not the search's own rebuild) must be proved at the printed value and not a step beyond it, and a
"no value in [a, b]" must fail at its far end. The suggested block, merged into the scenario's TOML, must prove.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
import tomli_w
from typer.testing import CliRunner

from paths import SCENARIOS
from visform import scenario as scn
from visform._compat import tomllib
from visform.cli import app
from visform.control import proof
from visform.control.proof import KNOBS, certify

pytestmark = pytest.mark.xdist_group("certified")

PROVED = SCENARIOS / "certificate_proved.toml"  # proved as shipped (0.05 m/s leader bound, decay 0.05)
VALUE = re.compile(r"^  (\S+): [^:]+: (\S+) \S+ \(proved; not proved at (\S+); now (\S+) ")
NONE = re.compile(r"^  (\S+): [^:]+: no value in \[\S+, \S+\] \S+ \(not proved at ([^,;]+)[^;]*; now (\S+) ")


def _broken(tmp_path, **changes) -> tuple[object, dict]:
    """certificate_proved.toml with ``changes`` ({table: {key: value}}) written to a file: a scenario that fails."""
    data = tomllib.loads(PROVED.read_text(encoding="utf-8"))
    for table, kv in changes.items():
        data.setdefault(table, {}).update(kv)
    path = tmp_path / "broken.toml"
    path.write_text(tomli_w.dumps(data), encoding="utf-8")
    return path, data


def _holds(path, *sets: str) -> bool:
    return all(v.holds for v in certify(scn.load(path, list(sets)), analyse=False))


def _merge(base: dict, block: dict) -> dict:
    out = dict(base)
    for table, kv in block.items():
        out[table] = {**out.get(table, {}), **kv}
    return out


def _check_output(path, data: dict, text: str) -> list[str]:
    """Every threshold line of ``visform certify``'s output bracketed by independent proofs, the suggested block
    merged into the scenario proved; the keys that got a value."""
    valued = []
    for line in text.splitlines():
        if m := VALUE.match(line):
            key, holds_at, fails_at, now = m.groups()
            assert _holds(path, f"{key}={holds_at}"), line  # proved at the printed value
            assert not _holds(path, f"{key}={fails_at}"), line  # and not a step beyond it
            valued.append(key)
        elif m := NONE.match(line):
            key, far, now = m.groups()
            assert float(far) != float(now) and not _holds(path, f"{key}={far}"), line  # not at the far end
    block = text[text.index("# visform certify --suggest"):]
    assert "proved for every follower" in block
    merged = _merge(data, tomllib.loads(block))
    assert all(v.holds for v in certify(scn.loads(tomli_w.dumps(merged), base_dir=SCENARIOS), analyse=False))
    return valued


def test_bisection_brackets_a_random_threshold():
    """``bisect_search`` on a predicate with a known threshold (x >= x*, on each knob's scale and rounding): the value it
    returns holds, the one a step beyond fails, within the proof budget."""
    seed = int(np.random.SeedSequence().entropy % 2**32)
    rng = np.random.default_rng(seed)
    for _ in range(200):
        knob = KNOBS[rng.integers(len(KNOBS))]
        a = float(rng.uniform(1, 100)) if not knob.integer else int(rng.integers(1, 200))
        b = a * float(rng.uniform(1.5, 8)) if knob.raise_helps else a * float(rng.uniform(0, 0.9))
        b = round(b) if knob.integer else b
        if knob.integer and not knob.raise_helps:
            b = min(b, a - 1)  # a range of one point (a = 1 rounded to b = 1) has nothing to search
        star = float(rng.uniform(min(a, b), max(a, b)))
        if knob.raise_helps:
            ok = lambda ch: ch["x"] >= star  # noqa: E731
        else:
            ok = lambda ch: ch["x"] <= star  # noqa: E731
        assert not ok({"x": proof.search_value(knob, a, b, 0.0)}), (seed, knob, a, b, star)  # the declared value fails
        good, bad, n, _ = proof.bisect_search(lambda t: {"x": proof.search_value(knob, a, b, t)}, ok, proof.SEARCH_PROOFS)
        if not ok({"x": proof.search_value(knob, a, b, 1.0)}):
            assert good is None, seed
            continue
        assert good is not None and ok(good) and not ok(bad) and n <= proof.SEARCH_PROOFS, (seed, knob, a, b, star)


def test_a_holding_scenario_needs_nothing():
    s = scn.load(PROVED)
    sg = proof.suggest(s, certify(s, analyse=False))
    assert sg.holds and sg.changes == {}


def test_leader_too_fast_prints_its_largest_speed_and_a_block_that_certifies(tmp_path):
    """The proved pair with a leader bound of 0.15 m/s (proved at 0.05): certify prints a value or "no value" for
    every searched bound, the leader speed's value between the leader's own 0.025 m/s and 0.15, and --suggest's
    block pasted in proves."""
    path, data = _broken(tmp_path, bounds={"leader_speed": 0.15})
    res = CliRunner().invoke(app, ["certify", str(path), "--suggest"])
    assert res.exit_code == 1, res.output  # not certified as declared
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("  ")]
    assert len(lines) == len(KNOBS) and all(VALUE.match(ln) or NONE.match(ln) for ln in lines), res.stdout
    valued = _check_output(path, data, res.stdout)
    speed = next(VALUE.match(ln).group(2) for ln in lines if ln.startswith("  bounds.leader_speed"))  # type: ignore[union-attr]
    assert "bounds.leader_speed" in valued and 0.025 <= float(speed) < 0.15


@pytest.mark.slow
def test_fast_funnel_prints_its_largest_decay_and_a_controller_block(tmp_path):
    """The proved pair with a funnel decaying at 0.3 /s: the decay's value (and --suggest's [controller] block,
    the controller's own tuning coming first in the stated order) proved by independent proofs (about 30 s)."""
    path, data = _broken(tmp_path, controller={"decay": 0.3})
    res = CliRunner().invoke(app, ["certify", str(path), "--suggest"])
    assert res.exit_code == 1, res.output
    valued = _check_output(path, data, res.stdout)
    assert "controller.decay" in valued and "[controller]" in res.stdout
