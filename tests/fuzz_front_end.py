"""Long fuzzing of the front end, one forked process per input (not collected by pytest).

    python3 tests/fuzz_front_end.py SEED COUNT [OUT_DIR]

Mutates tests/models/hh_small.cellml as test_hostile.py does (with a wider
character set: controls, surrogates, astral planes) and runs the whole
generator on each in a child process.  A child that dies (a crash inside
libcellml or the compiler) or raises anything but a CodegenError is reported
and its input kept in OUT_DIR (default ./fuzz-crashes).  This is how the two
libcellml 0.7 crashes (CDATA; non-equation top-level MathML) were found.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import random
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import test_hostile as th  # noqa: E402

from myoforge.codegen import generate  # noqa: E402
from myoforge.codegen.errors import CodegenError  # noqa: E402


def mutate(rng: random.Random) -> str:
    text = th.BASE
    for _ in range(rng.randint(1, 4)):
        kind = rng.choice(["delete", "insert", "replace", "duplicate"])
        i = rng.randint(0, len(text))
        j = min(len(text), i + rng.randint(0, 200))
        if kind == "delete":
            text = text[:i] + text[j:]
        elif kind == "insert":
            text = text[:i] + rng.choice(th._TAGS) + text[i:]
        elif kind == "replace":
            pools = [(0, 31), (32, 0x2FF), (0xD800, 0xDFFF), (0x10000, 0x10FFFF), (0xFFF0, 0xFFFF)]
            text = text[:i] + "".join(chr(rng.randint(*rng.choice(pools))) for _ in range(rng.randint(0, 20))) \
                + text[j:]
        else:
            text = text[:i] + text[i:j] + text[i:]
    return text


def _child(path):
    try:
        generate(path)
    except CodegenError:
        pass
    except Exception as exc:  # noqa: BLE001 - exactly what we are looking for
        print(f"{path}: {type(exc).__name__}: {exc}", file=sys.stderr)
        os._exit(3)
    os._exit(0)


def main():
    seed, count = int(sys.argv[1]), int(sys.argv[2])
    out = Path(sys.argv[3] if len(sys.argv) > 3 else "fuzz-crashes")
    out.mkdir(parents=True, exist_ok=True)
    rng = random.Random(seed)
    ctx = mp.get_context("fork")
    found = 0
    for k in range(count):
        path = out / f"s{seed}_{k}.cellml"
        path.write_bytes(mutate(rng).encode("utf-8", "surrogatepass"))
        proc = ctx.Process(target=_child, args=(str(path),))
        proc.start()
        proc.join(60)
        if proc.is_alive():
            proc.kill()
            print(f"HANG {path}")
            found += 1
        elif proc.exitcode != 0:
            print(f"CRASH (exit {proc.exitcode}) {path}")
            found += 1
        else:
            path.unlink()
    print(f"{count} inputs, {found} kept in {out}")


if __name__ == "__main__":
    main()
