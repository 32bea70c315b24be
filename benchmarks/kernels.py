"""Kernel benchmark (issue: code generator).  One command:

    python3 benchmarks/kernels.py [--cells 10000] [--repeat 20]
    python3 benchmarks/kernels.py --devset [DIR]    # only: cold builds of the development-set models

Measured in the same run, on one core, with a C harness (no Python in the
timed loops): ns per cell-evaluation of myoforge's RHS (scalar and batch,
10^4 cells in structure-of-arrays layout), ns per Jacobian evaluation (scalar
and batch), the same RHS from libcellml's generated C compiled with
``-O3 -march=native``, and codegen cold (empty cache, new process) and cached
(new process) times for the Shorten model.  Ratios are against libcellml's C
measured in this run.
"""
from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import libcellml

ROOT = Path(__file__).resolve().parent.parent
MODEL = ROOT / "cellml_models" / "shorten_fast.cellml"

HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "shorten_bench_kernel.h"
#include "model.h"

static double now(void) { struct timespec ts; clock_gettime(CLOCK_MONOTONIC, &ts); return ts.tv_sec + 1e-9 * ts.tv_nsec; }

int main(int argc, char **argv)
{
    int N = atoi(argv[1]), R = atoi(argv[2]);
    int ns = STATE_COUNT, nnz = MF_SHORTEN_BENCH_JAC_NNZ;
    double *y0 = createStatesArray(), *rates = createStatesArray();
    double *consts = createConstantsArray(), *cc = createComputedConstantsArray(), *alg = createAlgebraicVariablesArray();
    initialiseArrays(y0, rates, consts, cc, alg);
    computeComputedConstants(0.0, y0, rates, consts, cc, alg);
    double *aos = malloc(sizeof(double) * ns * N), *soa = malloc(sizeof(double) * ns * N);
    double *dy = malloc(sizeof(double) * ns * N), *jv = malloc(sizeof(double) * nnz * N);
    double *u = calloc(N, sizeof(double));
    srand(1);
    for (int c = 0; c < N; ++c)
        for (int j = 0; j < ns; ++j) {
            double v = y0[j] * (1.0 + 1e-3 * ((double)rand() / RAND_MAX - 0.5));
            aos[c * ns + j] = v; soa[j * N + c] = v;
        }
    double best[5] = {1e30, 1e30, 1e30, 1e30, 1e30}, sink = 0.0;
    for (int r = 0; r < R; ++r) {
        double t0 = now();
        for (int c = 0; c < N; ++c) mf_shorten_bench_rhs(1.0, aos + c * ns, NULL, u, dy + c * ns);
        double t1 = now();
        mf_shorten_bench_rhs_batch(N, 1.0, soa, NULL, u, dy);
        double t2 = now();
        for (int c = 0; c < N; ++c) mf_shorten_bench_jac(1.0, aos + c * ns, NULL, u, jv + c * nnz);
        double t3 = now();
        mf_shorten_bench_jac_batch(N, 1.0, soa, NULL, u, jv);
        double t4 = now();
        for (int c = 0; c < N; ++c) { computeRates(1.0, aos + c * ns, rates, consts, cc, alg); sink += rates[0]; }
        double t5 = now();
        double d[5] = {t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4};
        for (int k = 0; k < 5; ++k) if (d[k] < best[k]) best[k] = d[k];
        sink += dy[0] + jv[0];
    }
    printf("rhs_scalar %g\nrhs_batch %g\njac_scalar %g\njac_batch %g\nlibcellml_rhs %g\nsink %g\n",
           1e9 * best[0] / N, 1e9 * best[1] / N, 1e9 * best[2] / N, 1e9 * best[3] / N, 1e9 * best[4] / N, sink);
    return 0;
}
"""


def libcellml_c(folder: Path):
    parser = libcellml.Parser(False)
    model = parser.parseModel(MODEL.read_text())
    analyser = libcellml.Analyser()
    analyser.analyseModel(model)
    am = analyser.analyserModel()
    profile = libcellml.GeneratorProfile(libcellml.GeneratorProfile.Profile.C)
    profile.setInterfaceFileNameString("model.h")
    gen = libcellml.Generator()
    (folder / "model.h").write_text(gen.interfaceCode(am, profile))
    (folder / "model.c").write_text(gen.implementationCode(am, profile))


def codegen_times(tmp: Path) -> tuple[float, float]:
    code = textwrap.dedent(f"""
        import time; t = time.perf_counter()
        from myoforge.codegen import compile_model
        compile_model({str(MODEL)!r}, inputs=["wal_environment/I_HH"])
        print(time.perf_counter() - t)
    """)
    env = dict(os.environ, MYOFORGE_CACHE_DIR=str(tmp / "cache"))
    cold = float(subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp, capture_output=True, text=True, check=True).stdout.split()[-1])
    hit = float(subprocess.run([sys.executable, "-c", code], env=env, cwd=tmp, capture_output=True, text=True, check=True).stdout.split()[-1])
    return cold, hit


DEVSET = ROOT.parent / "shared" / "cellml" / "devset"

COLD_BUILD = """
import sys, time
t = time.perf_counter()
from myoforge.codegen import compile_model
mod = compile_model(sys.argv[1])
print(mod.N_STATES, time.perf_counter() - t)
"""


def devset_cold_builds(root: Path):
    """Every development-set model that builds: codegen + compile in a new process with an empty cache (the
    issue: <= 15 s for any model under 100 states).  Models that are refused or need a parameter file are
    listed as not built."""
    files = sorted(root.glob("*/data/*.cellml"))
    if not files:
        raise SystemExit(f"no development-set models under {root}")
    rows, refused = [], []
    for f in files:
        with tempfile.TemporaryDirectory() as d:
            env = dict(os.environ, MYOFORGE_CACHE_DIR=d)
            r = subprocess.run([sys.executable, "-c", COLD_BUILD, str(f)], env=env, cwd=d, capture_output=True,
                               text=True)
        name = f.parent.parent.name.removeprefix("physiology-cellml-")
        if r.returncode != 0:
            refused.append(name)
            continue
        states, seconds = r.stdout.split()[-2:]
        rows.append((name, int(states), float(seconds)))
    print(f"cold builds (codegen + compile, new process, empty cache) of {len(rows)} development-set models "
          f"({len(refused)} not built: refused, or need a parameter file)")
    print("| model | states | s |")
    print("|---|---|---|")
    for name, states, seconds in sorted(rows, key=lambda r: r[1]):
        print(f"| {name[:60]} | {states} | {seconds:.1f} |")
    under = [r for r in rows if r[1] < 100]
    if under:
        worst = max(under, key=lambda r: r[2])
        print(f"under 100 states: {len(under)} models, the slowest {worst[2]:.1f} s ({worst[0][:60]}, {worst[1]} "
              f"states; issue target <= 15 s)")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cells", type=int, nargs="+", default=[1000, 10000],
                    help="cell counts (10^3 fits in L2; 10^4, the issue's size, streams 112 arrays from memory)")
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--devset", nargs="?", const=str(DEVSET), default=None, metavar="DIR",
                    help="only: cold builds of every development-set model (default ../shared/cellml/devset)")
    args = ap.parse_args()
    if args.devset:
        devset_cold_builds(Path(args.devset))
        return
    from myoforge.codegen import build, generate

    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        src = generate(MODEL, inputs=["wal_environment/I_HH"], module_name="shorten_bench")
        src.write(tmp)
        libcellml_c(tmp)
        (tmp / "harness.c").write_text(HARNESS)
        cc = build.compiler()
        flags = list(build.kernel_cflags())
        vec = subprocess.run([cc, "-c", *flags, "-fopt-info-vec-optimized", "shorten_bench_kernel.c", "-o", "k.o"],
                             cwd=tmp, capture_output=True, text=True, check=True)
        vectorised = [ln for ln in vec.stderr.splitlines() if "loop vectorized" in ln]
        subprocess.run([cc, "-c", "-O3", "-march=native", "model.c", "-o", "model.o"], cwd=tmp, check=True)
        subprocess.run([cc, "-c", "-O2", "harness.c", "-o", "harness.o"], cwd=tmp, check=True)
        subprocess.run([cc, "k.o", "model.o", "harness.o", "-o", "bench", "-lmvec", "-lm"], cwd=tmp, check=True)
        results = {}
        for cells in args.cells:
            out = subprocess.run(["taskset", "-c", "0", "./bench", str(cells), str(args.repeat)], cwd=tmp,
                                 capture_output=True, text=True, check=True).stdout
            results[cells] = {k: float(v) for k, v in re.findall(r"(\w+) (\S+)", out)}
        cold, hit = codegen_times(tmp)

    print(f"Shorten fast (56 states, {src.ir.jacobian.nnz} Jacobian nonzeros), best of {args.repeat}, one core")
    print(f"kernel flags: {' '.join(flags)}; libcellml C: -O3 -march=native")
    print(f"batch cell loops vectorised by gcc: {len(vectorised)} ({'; '.join(v.split(': ')[0] for v in vectorised)})")
    for cells, r in results.items():
        lib = r["libcellml_rhs"]
        print()
        print(f"{cells} cells")
        print(f"{'measurement':44s} {'ns/cell':>10s} {'Mcell/s':>9s} {'vs libcellml':>13s}")
        rows = [("RHS, libcellml generated C (baseline)", lib), ("RHS, myoforge scalar", r["rhs_scalar"]),
                ("RHS, myoforge batch (SoA, simd)", r["rhs_batch"]), ("Jacobian, myoforge scalar", r["jac_scalar"]),
                ("Jacobian, myoforge batch", r["jac_batch"])]
        for name, ns in rows:
            print(f"{name:44s} {ns:10.1f} {1e3 / ns:9.2f} {lib / ns:12.2f}x")
        print(f"Jacobian cost / RHS cost: scalar {r['jac_scalar'] / r['rhs_scalar']:.2f}, batch "
              f"{r['jac_batch'] / r['rhs_batch']:.2f} RHS evaluations (central differences: {2 * 56}, forward: {56 + 1})")
    print()
    print(f"codegen + compile of Shorten, cold (empty cache, new process): {cold:.2f} s")
    print(f"cached (new process: import + hash): {hit:.3f} s")


if __name__ == "__main__":
    main()
