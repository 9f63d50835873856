"""The study's figures: the paper's Figs. 6-9 and the regime heat map, as PNG.

Only this module imports matplotlib (lazily, with the non-interactive Agg backend), so the rest
of the study runs where no plotting is installed. Every axis carries its unit; errors are shown
in degrees (people), inputs are SI.

Figures are sized for a README (about 900 px wide at 150 dpi) with 10-11 pt text.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

QDY_UNIT = r"(rad$^2$/s$^3$, PSD of the angular-acceleration noise)"
REQUIREMENT_DEG = 10.0  # the mission requirement of the paper (section 1): < 10 deg in eclipse

# One style per reference filter, shared by every figure.
REFERENCE_STYLE = {
    "conventional": dict(ls="--", marker="s", label="conventional MEKF (gyro + mag)"),
    "bias-aided": dict(ls=":", marker="^", label="bias-aided, eq. (6)"),
    "hybrid": dict(ls="-.", marker="D", label="hybrid (Fig. 1)"),
    "fused": dict(ls=(0, (5, 1, 1, 1)), marker="P", label="fused gyro+dynamics (ours)"),
}
FILTER_LABEL = {
    "conventional": "conventional MEKF",
    "bias-aided": "bias-aided (eq. 6)",
    "dynamics": "dynamics-aided (9-state)",
    "hybrid": "hybrid (Fig. 1)",
    "fused": "fused gyro+dynamics",
}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 10, "axes.titlesize": 11, "axes.labelsize": 10,
                         "legend.fontsize": 8, "figure.dpi": 150})
    return plt


def _requirement(ax) -> None:
    ax.axhline(REQUIREMENT_DEG, color="red", lw=1.5, alpha=0.8, zorder=0,
               label=f"requirement {REQUIREMENT_DEG:g} deg")


def _save(fig, path: Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


def fig6_max_error_vs_qdy(path: Path, q_dy: Sequence[float], tau_Nm: Sequence[float],
                          max_deg: np.ndarray, references: Mapping[str, np.ndarray],
                          filter_name: str = "dynamics") -> Path:
    """Fig. 6: ensemble mean of the max attitude error after sun loss vs ||Q_dy||.

    Parameters
    ----------
    q_dy : (n_q,) values of ||Q_dy|| (the filter's Q_dy scale; see the sweep's docstring).
    tau_Nm : (n_tau,) disturbance amplitudes, N m.
    max_deg : (n_tau, n_q) ensemble mean of the max error, deg, of ``filter_name``.
    references : name -> (n_tau,) ensemble mean max error (deg) of a filter that has no Q_dy,
        drawn as horizontal lines in the colour of its disturbance.
    """
    plt = _plt()
    from matplotlib.lines import Line2D

    fig, ax = plt.subplots(figsize=(8.0, 4.4))
    colors = plt.cm.viridis(np.linspace(0.0, 0.85, len(tau_Nm)))
    for k, (tau, c) in enumerate(zip(tau_Nm, colors)):
        ax.loglog(q_dy, max_deg[k], "-o", color=c, ms=4, lw=1.6)
        for name, vals in references.items():
            st = REFERENCE_STYLE.get(name, dict(ls="--", marker="", label=name))
            ax.axhline(vals[k], color=c, ls=st["ls"], lw=1.1, alpha=0.9)
    _requirement(ax)
    # Legend: colour = disturbance, line style = filter (one entry each, not one per pair).
    handles = [Line2D([], [], color=c, lw=2.5, label=f"tau = {tau:.0e} N m")
               for tau, c in zip(tau_Nm, colors)]
    handles.append(Line2D([], [], color="k", ls="-", marker="o", ms=4,
                          label=f"{FILTER_LABEL.get(filter_name, filter_name)}"))
    for name in references:
        st = REFERENCE_STYLE.get(name, dict(ls="--", marker="", label=name))
        handles.append(Line2D([], [], color="k", ls=st["ls"], label=st["label"] + " (no Q_dy)"))
    handles.append(Line2D([], [], color="red", lw=1.5, label=f"requirement {REQUIREMENT_DEG:g} deg"))
    ax.set_xlabel(r"$\|Q_{dy}\|$  " + QDY_UNIT)
    ax.set_ylabel("mean of max attitude error\nafter sun loss (deg)")
    ax.set_title("Fig. 6: max error vs dynamics process noise")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(handles=handles, loc="center left", bbox_to_anchor=(1.01, 0.5), framealpha=0.85)
    return _save(fig, path)


def fig7_max_error_vs_tau(path: Path, q_dy: Sequence[float], tau_Nm: Sequence[float],
                          max_deg: np.ndarray, references: Mapping[str, np.ndarray],
                          filter_name: str = "dynamics") -> Path:
    """Fig. 7: ensemble mean of the max attitude error vs disturbance amplitude, a line per Q_dy.

    Shapes as :func:`fig6_max_error_vs_qdy`; the references are drawn as black curves.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.4))
    colors = plt.cm.plasma(np.linspace(0.0, 0.9, len(q_dy)))
    for j, (q, c) in enumerate(zip(q_dy, colors)):
        ax.loglog(tau_Nm, max_deg[:, j], "-o", color=c, ms=3.5, lw=1.2,
                  label=rf"$\|Q_{{dy}}\|$ = {q:.0e}")
    for name, vals in references.items():
        st = REFERENCE_STYLE.get(name, dict(ls="--", marker="", label=name))
        ax.loglog(tau_Nm, vals, color="black", ls=st["ls"], marker=st["marker"], ms=5, lw=1.6,
                  label=st["label"])
    _requirement(ax)
    ax.set_xlabel(r"disturbance amplitude $\tau_d$ (N m)")
    ax.set_ylabel("mean of max attitude error\nafter sun loss (deg)")
    ax.set_title(f"Fig. 7: max error vs disturbance, {FILTER_LABEL.get(filter_name, filter_name)}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), framealpha=0.85)
    fig.set_size_inches(8.0, 4.4)
    return _save(fig, path)


def orbit_error_figure(path: Path, t_s: np.ndarray, errors: Mapping[str, np.ndarray],
                       eclipse: np.ndarray, ylabel: str, title: str,
                       log: bool = True, rms_window: int = 1) -> Path:
    """Figs. 8 and 9: an error time series per filter over one orbit, eclipse shaded.

    Parameters
    ----------
    t_s : (n,) time, s.  errors : name -> (n,) error in the unit of ``ylabel``.
    eclipse : (n,) bool, True in Earth's shadow.
    rms_window : if > 1, plot the RMS over consecutive blocks of this many samples (for noisy
        series such as the rate error at the gyro rate), at the blocks' mid times.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.2, 4.0))
    if rms_window > 1:
        m = (len(t_s) // rms_window) * rms_window
        blk = lambda a: np.asarray(a)[:m].reshape(-1, rms_window)   # noqa: E731
        t_s = blk(t_s).mean(axis=1)
        eclipse = blk(eclipse).mean(axis=1) > 0.5
        errors = {k: np.sqrt(np.nanmean(blk(v) ** 2, axis=1)) for k, v in errors.items()}
    t_min = np.asarray(t_s) / 60.0
    ecl = np.asarray(eclipse, dtype=bool)
    # Shade each eclipse interval.
    edges = np.flatnonzero(np.diff(np.r_[0, ecl.astype(int), 0]))
    for a, b in zip(edges[::2], edges[1::2]):
        ax.axvspan(t_min[a], t_min[min(b, len(t_min)) - 1], color="0.6", alpha=0.3, lw=0,
                   label="eclipse" if a == edges[0] else None)
    colors = {"conventional": "tab:blue", "dynamics": "tab:orange", "hybrid": "tab:green",
              "bias-aided": "tab:purple", "fused": "tab:red"}
    # Distinct widths and dashes: where the filters agree the curves lie on top of each other,
    # and the reader must still see that all of them are there.
    styles = {"conventional": dict(lw=2.4, alpha=0.55, ls="-"), "dynamics": dict(lw=1.1, ls="--"),
              "hybrid": dict(lw=1.1, ls=":"), "bias-aided": dict(lw=1.0, ls="-."),
              "fused": dict(lw=1.0, ls="-.")}
    for name, err in errors.items():
        ax.plot(t_min, err, color=colors.get(name), label=FILTER_LABEL.get(name, name),
                **styles.get(name, dict(lw=1.0)))
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("time (min)")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best", framealpha=0.85)
    return _save(fig, path)


def regime_heatmap(path: Path, winners: np.ndarray, row_labels: Sequence[str],
                   col_labels: Sequence[str], panel_labels: Sequence[str],
                   filter_names: Sequence[str], values_deg: np.ndarray | None = None,
                   xlabel: str = "", ylabel: str = "", title: str = "",
                   ties: np.ndarray | None = None) -> Path:
    """The regime map: which filter has the lowest eclipse error, one panel per third axis.

    Parameters
    ----------
    winners : (n_panel, n_row, n_col) int index into ``filter_names``.
    values_deg : same shape, the winner's error (deg), written in each cell.
    ties : same shape, bool: the win is not resolved by the Monte Carlo (cell text prefixed ``~``).
    """
    plt = _plt()
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    n_panel = winners.shape[0]
    palette = ["tab:blue", "tab:purple", "tab:orange", "tab:green", "tab:red", "tab:gray"]
    cmap = ListedColormap(palette[:len(filter_names)])
    fig, axes = plt.subplots(1, n_panel, figsize=(3.6 * n_panel + 1.0, 3.6), squeeze=False)
    for p, ax in enumerate(axes[0]):
        ax.imshow(winners[p], cmap=cmap, vmin=-0.5, vmax=len(filter_names) - 0.5,
                  aspect="auto", origin="lower")
        ax.set_xticks(range(len(col_labels)), col_labels, rotation=30, ha="right", fontsize=8)
        ax.set_yticks(range(len(row_labels)), row_labels if p == 0 else [""] * len(row_labels),
                      fontsize=8)
        ax.set_title(panel_labels[p], fontsize=10)
        ax.set_xlabel(xlabel)
        if p == 0:
            ax.set_ylabel(ylabel)
        from matplotlib.patches import Rectangle

        for i in range(winners.shape[1]):
            for j in range(winners.shape[2]):
                tie = ties is not None and ties[p, i, j]
                if tie:
                    # An unresolved win is faded: the colour is only the noisy front-runner.
                    ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, color="white", alpha=0.7,
                                           lw=0))
                if values_deg is not None:
                    v = values_deg[p, i, j]
                    ax.text(j, i, f"~{v:.2g}" if tie else f"{v:.2g}", ha="center", va="center",
                            fontsize=8, color="0.25" if tie else "white", fontweight="bold")
    handles = [Patch(color=palette[k], label=FILTER_LABEL.get(n, n))
               for k, n in enumerate(filter_names)]
    fig.legend(handles=handles, loc="lower center", ncol=len(filter_names), fontsize=8,
               bbox_to_anchor=(0.5, -0.01))
    if title:
        fig.suptitle(title, fontsize=11)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(Path(path), dpi=150)
    plt.close(fig)
    return Path(path)
