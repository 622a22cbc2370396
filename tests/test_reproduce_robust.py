"""``adaptlab reproduce``'s chapter V entries (the robust identifier, noise, probing, the tracking
precompensator): each runs to its own verdict, the numbers docs/afrc.md and docs/precomp.md quote.

A change of a verdict here is a change of a measured result: update the docs with it."""

from __future__ import annotations

import json
from pathlib import Path

from services.offline import reproduce
from services.offline.report import NOT_REPRODUCED, REPRODUCED

EXPECTED = {
    "thesis-ch5-robust-range": REPRODUCED, "thesis-ch5-robust-throttle": REPRODUCED,
    "thesis-ch5-noise02-range": REPRODUCED, "thesis-ch5-noise02-throttle": REPRODUCED,
    "thesis-ch5-noise05-range": REPRODUCED, "thesis-ch5-noise05-throttle": REPRODUCED,
    "thesis-ch5-probing-range": REPRODUCED, "thesis-ch5-probing-throttle": REPRODUCED,
    "thesis-ch5-tracking": NOT_REPRODUCED,
    # the plain range run keeps its honest verdict
    "thesis-afrc-pt326-range": NOT_REPRODUCED,
}


def test_chapter_5_entries_run_to_their_verdicts(tmp_path: Path) -> None:
    entries, _ = reproduce.registry()
    chosen = [e for e in entries if e.name in EXPECTED]
    assert len(chosen) == len(EXPECTED)
    for e in chosen:
        assert e.claim and e.measure and "section" in e.source, e.name
    _, sections = reproduce.reproduce(chosen, tmp_path)
    got = {s.anchor: s.verdict for s in sections}
    assert got == EXPECTED, {k: (v, EXPECTED[k]) for k, v in got.items() if v != EXPECTED[k]}
    by_name = {d["name"]: d for d in json.loads((tmp_path / "reproduce.json").read_text())}
    assert "robust IAE 65.5" in by_name["thesis-ch5-robust-range"]["headline"]
    assert "robust IAE 43.3" in by_name["thesis-ch5-robust-throttle"]["headline"]
