"""Figures of one run from its run directory: convergence (cost, collisions, both in-run bounds, and
the held-out certificate where there is one) and the trajectories of the first and the last policy
(the paper's Figs. 2, 4 and 6 for a single run)."""
from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from . import checkpoint as ckpt
from .display import bound_claim

VACUOUS_STYLE = dict(linestyle="none", marker="o", markersize=7, markerfacecolor="none", markeredgewidth=1.5, zorder=3)
UNDEFINED_COLOR = "0.85"
CERTIFICATE_STYLE = dict(linestyle="none", markersize=11, markeredgecolor="black", zorder=4)
CERTIFICATE_MARKERS = {"policy": "*", "controller": "P"}


def _series(records: list[dict], get) -> np.ndarray:
    """Values per iteration; an undefined bound (null) becomes NaN, which matplotlib draws as a gap."""
    return np.array([np.nan if get(r) is None else get(r) for r in records], dtype=float)


def _pct(p: float) -> str:
    return f"{100 * p:.3g}%"


def _draw_bound(ax, it: np.ndarray, values: np.ndarray, trivial: float, label: str, vacuous_label: str, style: str = "-") -> None:
    """A bound clipped at its trivial value (b for cost, 1 for a probability): a bound at or above it
    says nothing the task's declaration did not, so it is drawn as a hollow marker at the ceiling,
    never as a number beyond it (a spike of 36000 with b = 20 flattened the whole curve)."""
    vacuous = values >= trivial  # NaN (undefined) compares False: it stays a gap
    # Small dots too: a defined bound between two undefined ones has no segment to show it.
    (line,) = ax.plot(it, np.minimum(values, trivial), style, marker=".", markersize=3, label=label)
    if vacuous.any():
        ax.plot(it[vacuous], np.full(vacuous.sum(), trivial), color=line.get_color(), label=vacuous_label, **VACUOUS_STYLE)


def _mark_undefined(ax, it: np.ndarray, records: list[dict], bound_key: str) -> None:
    """Shade the iterations whose bound is undefined (a gap in its curve) and say why in the legend."""
    why: dict[str, list[int]] = defaultdict(list)
    for i, r in zip(it, records):
        if r["bound"][bound_key] is None:
            why[r["bound"].get("undefined_reason") or "no reason given"].append(int(i))
    for reason, its in why.items():
        for k, i in enumerate(its):
            shown = f"bound undefined at {len(its)} iteration{'s' * (len(its) > 1)} (gap): {reason}"
            ax.axvspan(i - 0.5, i + 0.5, color=UNDEFINED_COLOR, zorder=0, label=shown if k == 0 else None)


def _draw_certificate(ax, x: float, certificate: dict | None, key: str, trivial: float) -> None:
    """The held-out certificate's bound of each target at the run's last iteration: the claim, drawn
    apart from the in-run curve it is not (a filled marker; at the ceiling when vacuous)."""
    for t in (certificate or {}).get("targets", []):
        value = t.get(key)
        if value is None:
            continue
        ax.plot([x], [min(float(value), trivial)], marker=CERTIFICATE_MARKERS.get(t["target"], "D"), **CERTIFICATE_STYLE,
                label=f"held-out certificate, {t['target']} (K = {t['K']}){' vacuous' if value >= trivial else ''}: the claim")


def _claim_line(certificate: dict | None) -> str:
    """The held-out claim in one line, for the figure's title (the full text: certificate.json)."""
    if not certificate or not certificate.get("targets"):
        return "none yet (the held-out certificate is made once the run stops)"
    level = certificate.get("delta_claim", certificate.get("delta"))
    number = f"claim {certificate['claim']}, " if "claim" in certificate else ""
    def collision(p: float) -> str:
        return "vacuous (>= 100%)" if p >= 1.0 else f"<= {_pct(p)}"

    bounds = "; ".join(f"{t['target']}: P(collision) {collision(t['collision_bound'])}, E[cost] {bound_claim(t['cost_bound'], t['b'])}"
                       for t in certificate["targets"])
    return f"held-out certificate ({number}K = {certificate['targets'][0]['K']}, jointly w.p. >= {100 * (1 - level):.4g}%): {bounds}"


def convergence_figure(records: list[dict], certificate: dict | None = None):
    """Cost and collisions per iteration with both in-run bounds, kept to [0, b] and [0, 1], and the
    held-out certificate (certificate.json's record, or None) at the last iteration."""
    from matplotlib.figure import Figure

    if not records:
        raise ValueError("no progress records to draw")
    r0 = records[0]
    b, delta = float(r0["b"]), float(r0["delta"])
    it = np.array([r["iteration"] for r in records])
    # The two bounds are published together, each computed at delta/2; the figure states no
    # probability for them: the policy was chosen on the data they are computed on.
    each = f"eq. 5, at delta/2 = {_pct(delta / 2)}"
    fig = Figure(figsize=(12, 6), layout="constrained")
    ax_cost, ax_coll = fig.subplots(1, 2)

    ax_cost.plot(it, _series(records, lambda r: r["cost"]["mean"]), label="empirical cost (batch mean)")
    _draw_bound(ax_cost, it, _series(records, lambda r: r["bound"]["cost"]), b, f"in-run bound on cost ({each})",
                f"bound vacuous (>= b = {b:g})")
    # PROPS minimized this one alone, at delta (docs/protocol.md: predicted_bound).
    _draw_bound(ax_cost, it, _series(records, lambda r: r.get("predicted_bound")), b,
                f"in-run bound predicted before the batch (at delta = {_pct(delta)}, alone)", f"predicted bound vacuous (>= b = {b:g})", "--")
    _mark_undefined(ax_cost, it, records, "cost")
    _draw_certificate(ax_cost, float(it[-1]), certificate, "cost_bound", b)
    ax_cost.set(xlabel="iteration", ylabel=f"cost (declared bound b = {b:g})", title="Cost", ylim=(0, 1.05 * b))

    ax_coll.plot(it, _series(records, lambda r: r["collision_rate"]), label="collision rate (batch)")
    _draw_bound(ax_coll, it, _series(records, lambda r: r["bound"]["collision"]), 1.0, f"in-run bound on P(collision) ({each})",
                "bound vacuous (>= 1)")
    _mark_undefined(ax_coll, it, records, "collision")
    _draw_certificate(ax_coll, float(it[-1]), certificate, "collision_bound", 1.0)
    ax_coll.set(xlabel="iteration", ylabel="probability", title="Collisions", ylim=(0, 1.05))

    for ax in (ax_cost, ax_coll):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7.5, loc="upper center", bbox_to_anchor=(0.5, -0.14))  # below: the curves stay visible
    claim = _claim_line(certificate)
    fig.suptitle(
        f"{r0['run']}: {r0['algorithm']} on {r0['task']}, M={r0['M']}, L={r0['L']}. In-run bounds (the paper's eq. 5 on "
        f"the data that chose each policy): not a guarantee, not robust to lies.\nThe claim: {claim}",
        fontsize=9,
    )
    return fig


def plot_convergence(run_dir: Path, path: Path) -> Path:
    records = ckpt.read_progress(run_dir)
    if not records:
        raise ValueError(f"{run_dir} has no progress yet")
    cert_path = Path(run_dir) / "certificate.json"  # the latest claim (coordinator/certification.py)
    certificate = ckpt.read_json(cert_path) if cert_path.is_file() else None
    convergence_figure(records, certificate).savefig(path, dpi=110)
    return path


def plot_trajectories(run_dir: Path, out_dir: Path, n_rollouts: int = 60) -> list[Path]:
    """trajectories_first.png and trajectories_last.png: n_rollouts of the first and the last policy
    on the task's static obstacle set, outcomes in the legend, their mean cost and collisions in the
    title (rollout_worker/tasks/figures.py)."""
    from rollout_worker.tasks import make_task
    from rollout_worker.tasks.figures import plot_rollouts

    records = ckpt.read_progress(run_dir)
    if not records:
        raise ValueError(f"{run_dir} has no progress yet")
    task = make_task(ckpt.read_json(run_dir / ckpt.CONFIG)["task_spec"])
    out = []
    for name, rec in (("first", records[0]), ("last", records[-1])):
        # The policy as published: sigma (n,) or CMA-ES's lower-triangular factor (n, n), drawn as is.
        mu, factor = np.array(rec["policy"]["mu"]), np.array(rec["policy"]["factor"])
        path = out_dir / f"trajectories_{name}.png"
        plot_rollouts(task, mu, factor, n_rollouts, path, title=f"{rec['algorithm']}, iteration {rec['iteration']}")
        out.append(path)
    return out
