"""The comparisons a results report states, each computed from results.json.

No verdict is fixed text: every sentence is built from the runs it compares and
says ``holds`` or ``does not hold`` by what the numbers say. Each claim line in
the Markdown starts with its key in brackets (``[within:cfc-sca-fast]``), so a
test can find it and recompute the verdict independently from results.json.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

#: Planners compared against the oracle: within this fraction of its time at every power.
WITHIN = 0.05
#: What the paper reports (§4.2, read off Figs. 5 and 8): mission time per protocol and node power.
PAPER_TIMES_S = {
    100.0: {"cfc-sca": 50.0, "dwa": 50.0, "astar-sca": 200.0},
    200.0: {"cfc-sca": 60.0, "dwa": 60.0, "astar-sca": 60.0},
    500.0: {"cfc-sca": 50.0, "dwa": 50.0, "astar-sca": 50.0},
}


@dataclass(frozen=True)
class Claim:
    key: str
    text: str
    holds: bool

    def markdown(self) -> str:
        return f"- [{self.key}] {self.text} — **{'holds' if self.holds else 'does not hold'}**."


def times(results: dict[str, Any]) -> dict[tuple[str, float], float | None]:
    """Mission time (s, None if not completed) per (planner, node power), first seed of each."""
    out: dict[tuple[str, float], float | None] = {}
    for run in sorted(results["runs"], key=lambda r: r["seed"]):
        key = (run["planner"], float(run["node_power_mw"]))
        if key not in out:
            out[key] = run["mission_time_s"] if run.get("completed") else None
    return out


def _fmt(t: float | None) -> str:
    return f"{t:.1f} s" if t is not None else "not completed"


def claims(results: dict[str, Any]) -> list[Claim]:
    """Every comparison the report makes, in order."""
    t = times(results)
    planners = list(dict.fromkeys(p for p, _ in t))
    powers = sorted({w for _, w in t})
    out: list[Claim] = []
    if "oracle" in planners:
        for p in planners:
            if p == "oracle":
                continue
            pairs = [(w, t.get((p, w)), t.get(("oracle", w))) for w in powers]
            ok = all(a is not None and o is not None and a <= (1 + WITHIN) * o for _, a, o in pairs)
            detail = ", ".join(f"{w:g} mW {_fmt(a)} vs {_fmt(o)}" for w, a, o in pairs)
            out.append(Claim(f"within:{p}", f"{p} is within {WITHIN:.0%} of the oracle at every power ({detail})", ok))
    for p in planners:
        seq = [t.get((p, w)) for w in powers]
        if len(seq) < 2:
            continue
        ok = all(a is not None and b is not None and b <= a + 1e-9 for a, b in itertools.pairwise(seq))
        detail = " → ".join(_fmt(x) for x in seq)
        out.append(Claim(f"monotone:{p}", f"{p} is no slower as node power grows ({detail})", ok))
    energy: dict[str, list[float]] = {}
    for run in results["runs"]:
        if run.get("energy") is not None:
            energy.setdefault(run["planner"], []).append(float(run["energy"]))
    if len(energy) >= 2:
        mean = {p: sum(v) / len(v) for p, v in energy.items()}
        most = max(mean, key=lambda p: mean[p])
        detail = ", ".join(f"{p} {e:.0f}" for p, e in mean.items())
        out.append(
            Claim("energy:dwa", f"DWA spends the most energy, as in the paper (mean ∫|a|dt: {detail})", most == "dwa")
        )
    for base in ("cfc-sca", "astar-sca"):
        paper_p = f"{base}-paper"
        if paper_p not in planners:
            continue
        searched = next((p for p in planners if p in (base, f"{base}-fast")), None)
        if searched is None:
            continue
        pairs = [(w, t.get((paper_p, w)), t.get((searched, w))) for w in powers]
        # a searched run that completes is no slower than a fixed-K run that does not
        ok = all(b is not None and (a is None or b <= a + 1e-9) for _, a, b in pairs)
        detail = ", ".join(f"{w:g} mW {_fmt(a)} → {_fmt(b)}" for w, a, b in pairs)
        out.append(
            Claim(
                f"search:{base}",
                f"the minimum-time search makes {base} no slower than the paper's fixed K ({detail})",
                ok,
            )
        )
    if {"astar-sca-paper", "cfc-sca-paper"} <= set(planners) and 100.0 in powers:
        a, c = t.get(("astar-sca-paper", 100.0)), t.get(("cfc-sca-paper", 100.0))
        ok = a is not None and c is not None and a > c
        out.append(
            Claim(
                "paper:astar-slower",
                f"under the paper's protocol A*-SCA is slower than CFC-SCA at 100 mW, as the paper reports "
                f"(≈200 s vs ≈50 s); here {_fmt(a)} vs {_fmt(c)}",
                ok,
            )
        )
    return out
