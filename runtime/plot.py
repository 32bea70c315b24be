"""Quick plots of results (matplotlib, imported only when plotting)."""
from __future__ import annotations


def plot_cell(result, path, variables=None, title=None):
    """Plot chosen variables (default: the membrane potential and the crossbridge A_2 role, if declared)
    against time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = result.kernel
    if variables is None:
        variables = [k.membrane_potential() or k.state_names[0]]
        if "crossbridge_a2" in k.roles:
            variables.append(k.roles["crossbridge_a2"]["name"])
    fig, axes = plt.subplots(len(variables), 1, sharex=True, figsize=(8, 2.6 * len(variables)), squeeze=False)
    for ax, name in zip(axes[:, 0], variables):
        ax.plot(result.t, result[name], lw=1)
        ax.set_ylabel(f"{name}\n[{result.units(name)}]")
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel(f"{k.voi_name} [{result.units(k.voi_name)}]")
    fig.suptitle(title or k.name)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_fibre(result, path, positions=None, title=None):
    """Space-time map of V and the APs at chosen positions (mm; default 1/4, 1/2, 3/4 of the fibre)."""
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if positions is None:
        positions = [result.x[-1] * f for f in (0.25, 0.5, 0.75)]
    fig, (a, b) = plt.subplots(2, 1, figsize=(8, 7))
    top = result.propagated_peak() if np.isfinite(result.propagated_peak()) else float(np.max(result.V))
    im = a.pcolormesh(result.x, result.t, result.V, shading="auto", cmap="viridis",
                      vmin=float(np.min(result.V)), vmax=top + 10.0)
    fig.colorbar(im, ax=a, label="V [mV] (the stimulated node's overshoot clipped)", extend="max")
    a.set_xlabel("x [mm]")
    a.set_ylabel("t [ms]")
    for xp in positions:
        i = result.node(xp)
        b.plot(result.t, result.V[:, i], lw=1, label=f"x = {result.x[i]:.2f} mm")
    b.set_xlabel("t [ms]")
    b.set_ylabel("V [mV]")
    b.grid(alpha=0.3)
    b.legend()
    fig.suptitle(title or f"{result.model} fibre, dx = {result.settings['dx']} mm, dt = {result.settings['dt']} ms")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
