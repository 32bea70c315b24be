"""Quick plots of results (matplotlib, imported only when plotting)."""
from __future__ import annotations


def plot_cell(result, path, variables=None, title=None):
    """Plot chosen variables (default: the membrane potential and the crossbridge A_2 role, if declared)
    against time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    import numpy as np

    k = result.kernel
    why = ""
    if variables is None:
        chosen, why = k.membrane_potential_choice()
        variables = [chosen or k.state_names[0]]
        if "crossbridge_a2" in k.roles:
            variables.append(k.roles["crossbridge_a2"]["name"])
        else:  # no role: a state named A_2 (Razumova's crossbridges) is shown too, and said so
            a2 = [n for n in k.state_names if n.rsplit("/", 1)[-1].lower() in ("a_2", "a2")]
            if len(a2) == 1:
                variables.append(a2[0])
                why = (why + "; " if why else "") + f"{a2[0]} shown by its name (declare --role crossbridge_a2=C/V)"
    for name in variables:
        result[name]  # an unknown name fails here, naming the alternatives, before a figure is made
    fig, axes = plt.subplots(len(variables), 1, sharex=True, figsize=(8, 2.6 * len(variables)), squeeze=False)
    # the stimulus: where the stimulus role (else the first input) is nonzero, shaded on every panel
    stim = k.roles.get("stimulus", {}).get("name") or (k.input_names[0] if k.input_names else None)
    on = None
    if stim is not None and stim in result.names():
        on = np.abs(np.asarray(result[stim])) > 0
    for ax, name in zip(axes[:, 0], variables):
        ax.plot(result.t, result[name], lw=1, label=name)
        ax.set_ylabel(f"{_label(name)}\n[{_units(result.units(name))}]", fontsize=9)
        ax.grid(alpha=0.3)
        if on is not None and on.any():
            ax.fill_between(result.t, 0, 1, where=on, transform=ax.get_xaxis_transform(), color="0.5",
                            alpha=0.3, lw=0, label=f"stimulus on ({stim.rsplit('/', 1)[-1]})")
    for ax in axes[:, 0]:  # the full component/variable name (the axis label may be cut)
        ax.legend(loc="upper right", fontsize=7)
    axes[-1, 0].set_xlabel(f"time [{_units(result.units(k.voi_name))}]")
    fig.suptitle(title or k.name)
    if why:  # which of several potentials is shown, and how to choose another
        fig.text(0.5, 0.005, why, ha="center", va="bottom", fontsize=7, wrap=True)
    fig.tight_layout(rect=(0, 0.06 / len(variables) if why else 0, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def probe_positions(result) -> list:
    """1/4, 1/2 and 3/4 of the way from the stimulus to the farther end: distinct traces also for a centre
    stimulus (where 1/4 and 3/4 of the fibre mirror each other)."""
    s = result.x[result.stimulus_node]
    far = result.x[-1] if result.x[-1] - s >= s - result.x[0] else result.x[0]
    return [s + f * (far - s) for f in (0.25, 0.5, 0.75)]


def plot_fibre(result, path, positions=None, title=None):
    """Space-time map of V and the APs at chosen positions (mm; default :func:`probe_positions`), with the
    stimulus times marked."""
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if positions is None:
        positions = probe_positions(result)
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
    for j, ts in enumerate(result.stimulus_times):
        if result.t[0] <= ts <= result.t[-1]:
            b.axvline(ts, color="0.3", lw=0.8, ls="--",
                      label=f"stimulus at x = {result.x[result.stimulus_node]:.2f} mm" if j == 0 else None)
    b.set_xlabel("t [ms]")
    b.set_ylabel("V [mV]")
    b.grid(alpha=0.3)
    b.legend()
    fig.suptitle(title or f"{result.model} fibre, dx = {result.settings['dx']} mm, dt = {result.settings['dt']} ms")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _label(name: str, width: int = 22) -> str:
    """``component/variable`` as an axis label: the variable, then its component in brackets on a line of its
    own, each cut to ``width`` characters (the panel's legend has the full name)."""
    def cut(text):
        return text if len(text) <= width else text[: width - 3] + "..."

    comp, _, var = name.rpartition("/")
    return f"{cut(var)}\n({cut(comp)})" if comp else cut(var)


_UNIT_NAMES = {"millivolt": "mV", "millisecond": "ms", "micromolar": "uM", "millimolar": "mM",
               "microA_per_cm2": "uA/cm^2", "microF_per_cm2": "uF/cm^2", "dimensionless": "-"}


def _units(units: str) -> str:
    return _UNIT_NAMES.get(units, units.replace("_per_", "/"))
