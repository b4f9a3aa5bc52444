"""The campaign's summary (``summary.json``) and its text: counts, then per group of
(noise, wrong matches, landmarks, dropout) the success rate and the final-error
distribution (position m: median, p90, p99, max; heading deg: median, p90, max), the
estimation floor (``crb_position_m``: the Cramér-Rao bound of the final position,
`campaign.floor`; ``position_over_bound``: final position error / that bound, median and
p90 over the runs with both), then the failed runs. Errors of runs without a final pose
(exceptions, timeouts) are left out of the distributions but counted as failures."""

from __future__ import annotations

import math

import numpy as np

from firmware_py.app.campaign.spec import CampaignSpec

GROUP_KEYS = ("noise_deg", "outlier_ratio", "landmarks", "dropout_ratio")


def _stats(values: list[float], quantiles: dict[str, float | None]) -> dict:
    """Quantiles (None: the mean) of the finite values; None for each when there are none."""
    v = np.array([x for x in values if x is not None and math.isfinite(x)], float)
    if v.size == 0:
        return {name: None for name in quantiles}
    return {name: float(np.mean(v) if q is None else np.quantile(v, q))
            for name, q in quantiles.items()}


def group_stats(rows: list[dict]) -> dict:
    """Counts, success rate and error distribution of the rows of one group."""
    ok = sum(bool(r["success"]) for r in rows)
    return {
        "runs": len(rows), "succeeded": ok, "failed": len(rows) - ok,
        "success_rate": ok / len(rows) if rows else None,
        "position_error_m": _stats([r["position_error_m"] for r in rows],
                                   {"median": 0.5, "p90": 0.9, "p99": 0.99, "max": 1.0}),
        "heading_error_deg": _stats([r["heading_error_deg"] for r in rows],
                                    {"median": 0.5, "p90": 0.9, "max": 1.0}),
        "crb_position_m": _stats([r.get("crb_position_m") for r in rows], {"median": 0.5}),
        "position_over_bound": _stats([_over_bound(r) for r in rows],
                                      {"median": 0.5, "p90": 0.9}),
    }


def _over_bound(row: dict) -> float | None:
    """Final position error / its Cramér-Rao bound (None without either)."""
    err, bound = row.get("position_error_m"), row.get("crb_position_m")
    if err is None or bound is None or not (math.isfinite(err) and math.isfinite(bound)
                                            and bound > 0.0):
        return None
    return err / bound


def summarise(spec: CampaignSpec, runs_total: int, rows: list[dict], *, executed: int,
              lost: list[dict], wall_s: float, workers: int | None,
              interrupted: str | None = None) -> dict:
    """The summary of the finished ``rows`` (in spec order) after one invocation that
    executed ``executed`` runs in ``wall_s`` wall s; ``lost``: runs that produced no row
    (key, reason)."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in GROUP_KEYS), []).append(r)
    failed = [r for r in rows if not r["success"]]
    return {
        "name": spec.name, "scale": spec.scale, "transport": spec.transport,
        "runs_total": runs_total, "runs_finished": len(rows), "runs_executed": executed,
        "runs_succeeded": len(rows) - len(failed), "runs_failed": len(failed),
        "runs_lost": lost, "interrupted": interrupted, "workers": workers,
        "wall_s": wall_s,
        "runs_per_hour": executed / wall_s * 3600.0 if executed and wall_s > 0 else None,
        "run_wall_s_mean": _stats([r["wall_s"] for r in rows], {"mean": None})["mean"],
        "groups": [{**dict(zip(GROUP_KEYS, key, strict=True)), **group_stats(g)}
                   for key, g in groups.items()],
        "failures": [{k: r[k] for k in ("run", "key", "x0", "z0", "phi0_deg", *GROUP_KEYS,
                                        "seed", "failure")} for r in failed],
    }


def _length(m: float | None) -> str:
    if m is None:
        return "-"
    return f"{m * 100:.2f} cm" if m < 1.0 else f"{m:.2f} m"


def _angle(d: float | None) -> str:
    return "-" if d is None else f"{d:.3f} deg"


def group_label(g: dict) -> str:
    """``noise 0.2 deg, wrong matches 20 %, 100 landmarks`` (+ dropout when any)."""
    text = (f"noise {g['noise_deg']:g} deg, wrong matches {100 * g['outlier_ratio']:g} %, "
            f"{g['landmarks']} landmarks")
    return text + (f", dropout {100 * g['dropout_ratio']:g} %" if g["dropout_ratio"] else "")


def group_line(g: dict) -> str:
    """One line per group: success rate and error distribution."""
    p, h = g["position_error_m"], g["heading_error_deg"]
    text = (f"{group_label(g)}: {g['succeeded']}/{g['runs']} succeeded "
            f"({100 * g['success_rate']:.1f} %); position error median {_length(p['median'])}, "
            f"p90 {_length(p['p90'])}, p99 {_length(p['p99'])}, max {_length(p['max'])}; "
            f"heading error median {_angle(h['median'])}, max {_angle(h['max'])}")
    ratio, bound = g.get("position_over_bound") or {}, g.get("crb_position_m") or {}
    if ratio.get("median") is not None:
        text += (f"; achieved/bound median {ratio['median']:.2f}, p90 {ratio['p90']:.2f} "
                 f"(bound median {_length(bound['median'])})")
    return text


def head_line(s: dict) -> str:
    """The campaign's counts and speed."""
    rate = s["runs_per_hour"]
    speed = f", {rate:.0f} runs/h" if rate else ""
    n = s["workers"]
    where = f" on {n} worker{'s' if n != 1 else ''}" if n else ""
    return (f"campaign {s['name']}: {s['runs_finished']}/{s['runs_total']} runs finished, "
            f"{s['runs_executed']} executed{where} in {s['wall_s']:.0f} s{speed}; "
            f"{s['runs_succeeded']} succeeded, {s['runs_failed']} failed")


def text_lines(s: dict, reproduce=None, max_failures: int = 30) -> list[str]:
    """The summary as text: the head line, one line per group, the failed runs (each
    with ``reproduce(failure)``'s command when given), the runs without a result."""
    lines = [head_line(s), *(group_line(g) for g in s["groups"])]
    failures = s["failures"]
    if failures:
        lines.append(f"failed runs ({len(failures)}):")
        for f in failures[:max_failures]:
            lines.append(f"  run {f['run']} ({f['x0']:g}, {f['z0']:g}, {f['phi0_deg']:g} deg) "
                         f"seed {f['seed']}, {group_label(f)}: {f['failure']}")
            if reproduce is not None:
                lines.append(f"    {reproduce(f)}")
        if len(failures) > max_failures:
            lines.append(f"  ... {len(failures) - max_failures} more in results.parquet")
    for lost in s["runs_lost"]:
        lines.append(f"no result (runs again next time): run {lost['run']}: {lost['reason']}")
    if s["interrupted"]:
        lines.append(f"interrupted ({s['interrupted']}): the same command resumes the "
                     f"{s['runs_total'] - s['runs_finished']} missing runs")
    return lines
