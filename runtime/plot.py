"""Quick plots of results (matplotlib, imported only when plotting)."""
from __future__ import annotations


def plot_cell(result, path, variables=None, title=None):
    """Plot chosen variables (default: membrane potential and A_2 if present) against time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k = result.kernel
    if variables is None:
        variables = [n for n in k.state_names if n.endswith("/vS")][:1] or [k.state_names[0]]
        variables += [n for n in k.state_names if n.endswith("/A_2")][:1]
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
