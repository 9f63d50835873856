"""``ads study table3``: Table 3 recomputed from Table 2 beside the paper's values.

The numbers and the notes on each discrepancy come from :func:`ads.models.disturbance.table3`
(the one place that evaluates eqs. 14-17); this module only shapes them for people and JSON.
"""

from __future__ import annotations

from ads.models.disturbance import table3

KEYS = ("gravity_gradient", "solar_pressure", "magnetic", "aerodynamic", "total")


def table3_record() -> dict:
    """``{key: {"computed": N m, "paper": N m, "ratio": computed/paper, "note": str}}`` for
    gravity_gradient, solar_pressure, magnetic, aerodynamic and total."""
    rows = {r["model"]: r for r in table3()}
    missing = [k for k in KEYS if k not in rows]
    if missing:
        raise RuntimeError(f"ads.models.disturbance.table3() lacks rows {missing}")
    return {k: {"computed": float(rows[k]["computed_Nm"]), "paper": float(rows[k]["paper_Nm"]),
                "ratio": float(rows[k]["ratio"]), "note": rows[k]["note"]} for k in KEYS}


def table3_text() -> str:
    rec = table3_record()
    lines = ["Table 3: disturbance torques (N m), computed from Table 2 vs the paper", "",
             f"{'torque':<18}{'computed':>12}{'paper':>12}{'ratio':>8}"]
    for k in KEYS:
        r = rec[k]
        lines.append(f"{k:<18}{r['computed']:>12.3g}{r['paper']:>12.3g}{r['ratio']:>8.2f}")
    lines += ["", "Notes:"]
    lines += [f"- {k}: {rec[k]['note']}" for k in KEYS]
    return "\n".join(lines) + "\n"
