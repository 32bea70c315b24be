"""Mechanics benchmark: Q2/Q1 boxes with active fibre stress, time per Newton iteration.

    python3 benchmarks/mechanics.py            # 4x4x8 and 8x8x16 elements

A box (fibres along its long axis x, both x-faces fixed: isometric) with A_2
varying along it (0.5 to 1 of A2_max, so the deformation is not trivial) and
A_1 = 40 uM, in 2 load steps.  Printed per mesh: unknowns, Newton iterations
per load step, and the time per Newton iteration split into assembly
(residual + consistent tangent: the law's S and tangent from the generated C
kernel where built, contractions in NumPy) and the sparse direct solve (SciPy
SuperLU, COLAMD); then one assembly with each implementation of the law.  One core (the script pins itself to CPU 0 where it can).
Target in issue 6: <= 10 s per Newton iteration for 8x8x16 (~30k unknowns).
"""
from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import time  # noqa: E402

import numpy as np  # noqa: E402

from myoforge.runtime.mechanics import Mechanics, MuscleMaterial, box_mesh  # noqa: E402

MAT = MuscleMaterial(c1=0.02, c2=0.03, A2_max=1.0)  # MPa; the thesis gives no c1, c2: illustrative values


timings = []


def case(shape):
    size = (2.0 * shape[2], 1.0 * shape[0], 1.0 * shape[1])  # mm, long axis x
    mesh = box_mesh(size=size, shape=(shape[2], shape[0], shape[1]))
    t0 = time.perf_counter()
    m = Mechanics(mesh, MAT, fibre=(1, 0, 0))
    setup = time.perf_counter() - t0
    # A_2 at the quadrature points, 0.5 .. 1 of A2_max along the fibres (varying across them only would
    # leave u = 0 exact: the fibre stress would then be divergence-free)
    Xq = np.einsum("qa,eaI->eqI", m.N2, mesh.nodes[mesh.elements])
    m.set_activation(40.0, MAT.A2_max * (0.5 + 0.5 * Xq[..., 0] / size[0]))
    X = mesh.nodes
    ends = [np.nonzero(X[:, 0] < 1e-9)[0], np.nonzero(X[:, 0] > size[0] - 1e-9)[0]]
    fixed = [(n, c, 0.0) for n in ends for c in range(3)]
    t0 = time.perf_counter()
    sol = m.solve(fixed, load_steps=2, tol=1e-9)
    wall = time.perf_counter() - t0
    st = sol.stats
    its = st["newton_iterations"]
    assembled = its + len(st["per_step"])  # one assembly per iteration plus one per load step's start
    force = m.reaction_force(sol.u, sol.p, ends[1])
    # one assembly at the solution with each implementation of the law, for the ratio
    per = {}
    for backend in ("numpy", "c"):
        m.backend = backend
        try:
            t0 = time.perf_counter()
            m.residual(sol.u, sol.p, tangent=True)
            per[backend] = time.perf_counter() - t0
        except ValueError:
            per[backend] = float("nan")
    m.backend = "auto"
    timings.append((shape, per))
    a, sv = st["assembly_seconds"] / assembled, st["solve_seconds"] / max(its, 1)
    print(f"| {shape[0]}x{shape[1]}x{shape[2]} | {m.n} | {st['per_step']} | {a:.2f} | {sv:.2f} | {a + sv:.2f} | "
          f"{wall:.1f} | {setup:.2f} | {force[0]:.4f} |", flush=True)


def main():
    try:
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    except (AttributeError, OSError):
        pass
    print("| elements | unknowns | Newton its per load step | assembly s (residual + tangent) | solve s | "
          "s per Newton iteration | whole solve s | set-up s | reaction F_x [N] |")
    print("|---|---|---|---|---|---|---|---|---|")
    for shape in ((4, 4, 8), (8, 8, 16)):
        case(shape)
    print()
    print("one assembly (residual + tangent) at the solution, by implementation of the law:")
    for shape, per in timings:
        print(f"  {shape[0]}x{shape[1]}x{shape[2]}: NumPy law {per['numpy']:.3f} s, generated C law {per['c']:.3f} s")


if __name__ == "__main__":
    main()
