"""Stage 5: generated sources -> compiled, imported extension module, with a cache.

Cache key = SHA-256 of everything that changes the binary: the model file(s)
bytes, the options (inputs, parameters, outputs, passes), the generator's own
source, the compiler's version and flags, the Python ABI and the Cython
version.  Nothing else.

The key also holds the libcellml and sympy versions (they shape the
generated code) and, for ``-march=native`` builds, the host CPU.

Concurrency: a build claims ``<key>.lock`` with ``fcntl.flock``; it builds in
a temporary folder, imports the new module in a *child process* (so a module
that cannot load, e.g. ``undefined symbol: __gcov_merge_add`` from foreign
CFLAGS, is never installed), writes the module's SHA-256 beside it and
``os.replace``-s the folder to ``<key>/``.  A failed build is moved aside to
``<key>.failed-*`` and never seen as an entry.  A second process waiting on
the lock finds the finished entry.

Healing: before a cached module is loaded, its bytes are checked against the
stored SHA-256 (a truncated ``.so`` would otherwise kill the process with
SIGBUS when mapped); a module that fails the check or fails to import is
moved aside to ``<key>.bad-*`` and rebuilt once; if that fails too, a
:class:`CompileError` says so.  ``myoforge cache info|clean`` shows and
removes the leftovers (:func:`cache_report`, :func:`clean_cache`).
"""
from __future__ import annotations

import fcntl
import hashlib
import importlib.machinery
import importlib.util
import json
import logging
import os
import shutil
import re
import subprocess
import sys
import sysconfig
import tempfile
import time
from functools import lru_cache
from pathlib import Path

from .errors import CacheError, CompileError

log = logging.getLogger("myoforge.codegen")
TIMINGS = "timings.json"  # in a cache entry: the seconds of each stage of the build that made it

GENERATOR_VERSION = "0.5"  # 0.5: the metadata as <prefix>_metadata() in the kernel source, the wrapper from the module name alone; 0.4: the NumPy-facing functions in the compiled-once binding (codegen/_binding.pyx); 0.3.1: long kernels in parts, long LU plans as tables; 0.3: df/dp and output derivatives (sensitivities); 0.2: model roles
# -mtune=generic: -march=native also tunes for the host, and on AMD Zen 3 (-mtune=znver3) gcc 12's RTL
# combiner took 49 of 56 s on Shorten's batch LU factorisation (5 s with generic tuning); the kernels
# run as fast either way (benchmarks/kernels.py on that host, within its noise).  The instruction set
# stays the host's.
# -fno-trapping-math: gcc does not if-convert a select whose operands could raise a floating-point exception
# flag, and "control flow in loop" then kept every batch loop scalar (libm exp/expm1/log1p one cell at a
# time).  Nothing in myoforge reads the exception flags; no value changes (contraction stays off).
DEFAULT_KERNEL_CFLAGS = (
    "-O3", "-march=native", "-mtune=generic", "-fno-math-errno", "-fno-trapping-math", "-ffp-contract=off",
    "-fopenmp-simd", "-DMYOFORGE_SIMD_MATH",
)
DEFAULT_WRAPPER_CFLAGS = ("-O0",)  # the wrapper is module set-up only (codegen/_binding holds the functions)
COMPILE_TIMEOUT = float(os.environ.get("MYOFORGE_COMPILE_TIMEOUT", "600"))  # seconds per translation unit
LIBS = ("-lmvec", "-lm")


def cache_dir() -> Path:
    """``$MYOFORGE_CACHE_DIR`` or ``$XDG_CACHE_HOME/myoforge`` (default ``~/.cache/myoforge``)."""
    env = os.environ.get("MYOFORGE_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "myoforge"


def compiler() -> str:
    return os.environ.get("CC") or sysconfig.get_config_var("CC").split()[0] or "cc"


def kernel_cflags() -> tuple[str, ...]:
    extra = os.environ.get("MYOFORGE_CFLAGS")
    return tuple(extra.split()) if extra else DEFAULT_KERNEL_CFLAGS


@lru_cache(maxsize=None)
def _compiler_version(cc: str) -> str:
    try:
        out = subprocess.run([cc, "--version"], capture_output=True, text=True, timeout=30)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise CompileError(f"C compiler '{cc}' cannot be run: {exc}", [cc, "--version"]) from None
    return out.stdout.splitlines()[0] if out.stdout else "unknown"


@lru_cache(maxsize=None)
def generator_fingerprint() -> str:
    """Hash of the code generator's own source files and version."""
    h = hashlib.sha256(GENERATOR_VERSION.encode())
    root = Path(__file__).parent
    for f in sorted([*root.rglob("*.py"), *root.rglob("*.pyx")]):  # the .pyx: the binding every module imports
        h.update(f.relative_to(root).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()


def _version(dist: str) -> str:
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return "absent"


@lru_cache(maxsize=None)
def host_cpu() -> str:
    """The CPU model and feature flags (``-march=native`` code runs only where these match)."""
    import platform

    text = ""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith(("model name", "flags")):
                    text += line
                if line.strip() == "":
                    break
    except OSError:
        pass
    return platform.machine() + ":" + hashlib.sha256(text.encode()).hexdigest()[:16]


def cache_key(files, options: dict) -> str:
    """Key for a model built from ``files`` (paths) with ``options`` (JSON-able)."""
    import Cython

    h = hashlib.sha256()
    for f in files:
        h.update(Path(f).read_bytes())
        h.update(b"\0")
    cc = compiler()
    h.update(json.dumps({
        "options": options,
        "generator": generator_fingerprint(),
        "cc": cc,
        "cc_version": _compiler_version(cc),
        "cflags": kernel_cflags(),
        "wrapper_cflags": DEFAULT_WRAPPER_CFLAGS,
        "python": sysconfig.get_config_var("EXT_SUFFIX") or sys.version,
        "cython": Cython.__version__,
        "libcellml": _version("libcellml"),
        "sympy": _version("sympy"),
        "cpu": host_cpu() if any("native" in f for f in kernel_cflags()) else "",
    }, sort_keys=True).encode())
    return h.hexdigest()


@lru_cache(maxsize=None)
def _prctl():
    """libc's prctl, looked up in the parent (nothing may be imported between fork and exec), or None."""
    try:
        import ctypes

        return ctypes.CDLL("libc.so.6", use_errno=True).prctl
    except Exception:  # noqa: BLE001 - not Linux/glibc: the process-group kill below still applies
        return None


# The compiler runs under a small shell that is told (PR_SET_PDEATHSIG) when this process dies, even by
# kill -9, and then kills its whole process group: the driver and cc1, which the driver's own death leaves
# running (a death signal is not inherited across fork).
_GUARD = 'trap "kill -KILL 0" TERM; "$@" & wait $!'


def _spawn(cmd, cwd, **kw):
    """A compiler process in its own process group, so that it and its children (cc1) can be ended together;
    on Linux the group is also killed if this process dies, even by kill -9 (see ``_GUARD``)."""
    if shutil.which(cmd[0]) is None:
        raise CompileError(f"cannot run {cmd[0]}: not found (install a C compiler, or set CC)", cmd)
    prctl = _prctl()
    argv, pre = cmd, None
    if prctl is not None and os.path.exists("/bin/sh"):
        argv, pre = ["/bin/sh", "-c", _GUARD, "myoforge-build", *cmd], (lambda: prctl(1, 15))  # SIGTERM
    try:
        return subprocess.Popen(argv, cwd=cwd, start_new_session=True, preexec_fn=pre, **kw)
    except OSError as exc:
        raise CompileError(f"cannot run {cmd[0]}: {exc}", cmd) from None


def _end(proc):
    """Kill a compiler process group (driver and cc1) that is still running."""
    import signal

    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        proc.wait()


def _run(cmd, cwd, timeout: float = 600):
    proc = _spawn(cmd, cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        _end(proc)
        raise CompileError(f"compilation took more than {timeout:g} s and was stopped", cmd) from None
    except BaseException:  # Ctrl-C, SIGTERM (as SystemExit): no compiler left behind
        _end(proc)
        raise
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def translation_units(kernel_c: Path) -> int:
    """How many translation units the generated kernel source is cut into (its second line says)."""
    with open(kernel_c, encoding="utf-8") as f:
        head = f.readline() + f.readline()
    m = re.search(r"myoforge translation units: (\d+)", head)
    return int(m.group(1)) if m else 1


def _compiler_failure(kernel_c: Path, output: str) -> str:
    """What failed: the C compiler (or its crash), and in which generated function, with its size."""
    crashed = "internal compiler error" in output or "Segmentation fault" in output or "Killed" in output
    what = ("the C compiler crashed on generated code (an internal compiler error, or killed: out of memory?)"
            if crashed else "the C compiler failed on generated code")
    names = re.findall(r"In function [\u2018'`]([A-Za-z_][A-Za-z0-9_]*)[\u2019']", output)
    if not names:
        return what
    name = names[-1]
    try:
        lines = kernel_c.read_text(encoding="utf-8").split("\n")
        start = next(i for i, line in enumerate(lines) if f" {name}(" in line and not line.endswith(";"))
        end = next(i for i in range(start, len(lines)) if lines[i] == "}")
        size = f", {end - start + 1} lines of C"
    except (OSError, StopIteration):
        size = ""
    hint = ("; kernels longer than codegen/printers/c.py's SPLIT_* limits are printed in parts, so report the "
            "model; MYOFORGE_CFLAGS='-O1' may get past it" if crashed else "")
    return f"{what}, in {name}{size}{hint}"


def start_cython(build: Path, module_name: str, wrapper_pyx: str):
    """Start Cython on the wrapper ``build/wrapper_pyx`` (to ``<module_name>_wrap.c``); returns (command,
    process), for :func:`compile_extension`.  The wrapper depends on the module's name alone, so
    :func:`build_cached` starts this before the kernels are generated."""
    cmd = [sys.executable, "-m", "cython", "-3", "--fast-fail", wrapper_pyx, "-o", f"{module_name}_wrap.c"]
    return cmd, _spawn(cmd, build, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def compile_extension(build: Path, module_name: str, kernel_c: str, wrapper_pyx: str, cython=None) -> Path:
    """Cythonize and compile sources in ``build``; return the extension's path.

    The kernel source is compiled as the translation units the printer cut it
    into (``-DMF_TU=k``, balanced by estimated compile time), all at once and
    while Cython writes the wrapper (``cython``: the job :func:`start_cython`
    started, if it was started earlier): the C compiler is most of a cold build."""
    py_include = sysconfig.get_paths()["include"]
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    cc = compiler()
    n_units = translation_units(Path(build) / kernel_c)
    objs = []
    jobs = []

    def start(cmd):
        jobs.append((cmd, _spawn(cmd, build, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)))

    def finish(job):
        cmd, p = job
        try:
            out, _ = p.communicate(timeout=COMPILE_TIMEOUT)
        except subprocess.TimeoutExpired:
            raise CompileError(f"the C compiler took more than {COMPILE_TIMEOUT:g} s on generated code and was "
                               "stopped (MYOFORGE_COMPILE_TIMEOUT)", cmd) from None
        if p.returncode != 0:
            raise CompileError(_compiler_failure(Path(build) / kernel_c, out), cmd, out)

    try:
        cython_cmd, cython = cython if cython is not None else start_cython(build, module_name, wrapper_pyx)
        jobs.append((cython_cmd, cython))
        for k in range(n_units):
            obj = Path(kernel_c).with_suffix(f".{k}.o" if n_units > 1 else ".o").name
            start([cc, "-c", "-fPIC", *kernel_cflags(), *([f"-DMF_TU={k}"] if n_units > 1 else []),
                   f"-I{py_include}", "-I.", kernel_c, "-o", obj])
            objs.append(obj)
        try:
            out, _ = cython.communicate(timeout=COMPILE_TIMEOUT)
        except subprocess.TimeoutExpired:
            raise CompileError(f"Cython took more than {COMPILE_TIMEOUT:g} s on the generated wrapper", cython_cmd) from None
        if cython.returncode != 0:
            raise CompileError("Cython failed on the generated wrapper", cython_cmd, out)
        start([cc, "-c", "-fPIC", *DEFAULT_WRAPPER_CFLAGS, f"-I{py_include}", "-I.", f"{module_name}_wrap.c",
               "-o", f"{module_name}_wrap.o"])
        objs.append(f"{module_name}_wrap.o")
        for job in jobs[1:]:
            finish(job)
    finally:  # an error, Ctrl-C or SIGTERM: the other compiles are ended too, never left running
        for _, p in jobs:
            _end(p)
    target = f"{module_name}{suffix}"
    link = [cc, "-shared", *objs, "-o", target, *LIBS]
    proc = _run(link, build)
    if proc.returncode != 0:
        raise CompileError("linking the kernel module failed", link, proc.stdout + proc.stderr)
    return build / target


def import_extension(module_name: str, path: Path):
    loader = importlib.machinery.ExtensionFileLoader(module_name, str(path))
    spec = importlib.util.spec_from_file_location(module_name, str(path), loader=loader)
    module = importlib.util.module_from_spec(spec)
    loader.exec_module(module)
    return module


_loaded: dict = {}
DIGEST = "module.sha256"


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def verify_import(path: Path, module_name: str) -> str | None:
    """Import the module at ``path`` in a child process: None if it loads, else what went wrong."""
    code = ("import sys, importlib.machinery as m, importlib.util as u\n"
            "l = m.ExtensionFileLoader(sys.argv[1], sys.argv[2])\n"
            "s = u.spec_from_file_location(sys.argv[1], sys.argv[2], loader=l)\n"
            "l.exec_module(u.module_from_spec(s))\n")
    try:
        proc = subprocess.run([sys.executable, "-c", code, module_name, str(path)], capture_output=True,
                              text=True, timeout=120)
    except subprocess.TimeoutExpired:
        return "importing it took more than 120 s"
    if proc.returncode == 0:
        return None
    if proc.returncode < 0:
        return f"importing it killed the process ({_signal_name(-proc.returncode)})"
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else f"exit status {proc.returncode}"


def _signal_name(sig: int) -> str:
    import signal

    try:
        return signal.Signals(sig).name
    except ValueError:
        return f"signal {sig}"


def _entry_problem(entry: Path, so: Path) -> str | None:
    """Why a cached entry cannot be loaded as it stands (missing, damaged), or None."""
    if not so.exists():
        return "missing"
    digest = entry / DIGEST
    if not digest.exists():
        return "it has no checksum (built by an older myoforge, or the entry is incomplete)"
    if digest.read_text().strip() != _sha256(so):
        return "its bytes do not match the checksum written when it was built (damaged or truncated)"
    return None


def _quarantine(root: Path, entry: Path, why: str) -> None:
    import warnings

    bad = root / f"{entry.name}.bad-{time.time_ns()}"
    try:
        os.replace(entry, bad)
    except OSError:
        shutil.rmtree(entry, ignore_errors=True)
    warnings.warn(f"myoforge cache: the entry {entry} could not be used ({why}); moved aside to {bad.name} and "
                  "rebuilt", stacklevel=3)


def build_cached(key: str, module_name: str, write_kernels, wrapper) -> object:
    """Return the module for ``key`` from the cache, building it on a miss.

    ``write_kernels(folder) -> kernel_c_name`` writes the generated kernel
    source and header; it is called only on a miss, after Cython has been
    started on ``wrapper()`` (the wrapper's text, printed only on a miss too),
    so the two run side by side.  A damaged entry is moved aside and rebuilt once (see the module
    docstring).
    """
    if key in _loaded:
        return _loaded[key]
    root = cache_dir()
    entry = root / key
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    so = entry / f"{module_name}{suffix}"
    if _entry_problem(entry, so) is None:
        # a finished entry needs no lock to be read (entries are published whole by os.replace and never
        # changed in place), so a read-only cache serves what it holds; one that does not import is
        # quarantined and rebuilt under the lock below
        try:
            module = import_extension(module_name, so)
        except Exception:  # noqa: BLE001
            pass
        else:
            _loaded[key] = module
            return module
    try:
        root.mkdir(parents=True, exist_ok=True)
        open(root / f"{key}.lock", "w").close()
    except OSError as exc:
        raise CacheError(f"the kernel cache {root} cannot be written ({exc.strerror or exc}), and it holds no "
                         f"usable build of {module_name}: point MYOFORGE_CACHE_DIR to a writable folder") from None
    for attempt in (1, 2):
        with open(root / f"{key}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                problem = _entry_problem(entry, so)
                if problem is not None and problem != "missing" and entry.exists():
                    _quarantine(root, entry, problem)
                if problem is not None:
                    _build_entry(root, entry, module_name, write_kernels, wrapper)
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)
        try:
            module = import_extension(module_name, so)
        except Exception as exc:  # noqa: BLE001 - ImportError and friends from a module that passed its check
            if attempt == 2:
                raise CompileError(f"the freshly built kernel module {so} cannot be imported: {exc}",
                                   [str(so)]) from None
            with open(root / f"{key}.lock", "w") as lock:
                fcntl.flock(lock, fcntl.LOCK_EX)
                try:
                    if entry.exists():
                        _quarantine(root, entry, f"import failed: {exc}")
                finally:
                    fcntl.flock(lock, fcntl.LOCK_UN)
            continue
        _loaded[key] = module
        return module
    raise AssertionError("unreachable")


def _build_entry(root: Path, entry: Path, module_name: str, write_kernels, wrapper):
    tmp = Path(tempfile.mkdtemp(prefix=f"{entry.name}.tmp-", dir=root))
    cython = None
    try:
        t0 = time.perf_counter()
        pyx = f"{module_name}.pyx"
        (tmp / pyx).write_text(wrapper())
        cython = start_cython(tmp, module_name, pyx)
        kernel_c = write_kernels(tmp)
        t1 = time.perf_counter()
        so = compile_extension(tmp, module_name, kernel_c, pyx, cython)
        for f in tmp.glob("*.o"):
            f.unlink()
        t2 = time.perf_counter()
        problem = verify_import(so, module_name)
        _record_timings(tmp, {"generate": t1 - t0, "compile": t2 - t1, "verify import": time.perf_counter() - t2})
        if problem is not None:
            raise CompileError(f"the built kernel module does not import ({problem}); it was not installed in the "
                               "cache (unusual MYOFORGE_CFLAGS or CC?)", [sys.executable, "-c", "import", str(so)],
                               problem)
        (tmp / DIGEST).write_text(_sha256(so) + "\n")
        if entry.exists():  # a stale, incomplete folder: move it aside first
            shutil.move(str(entry), str(root / f"{entry.name}.stale-{time.time_ns()}"))
        os.replace(tmp, entry)
    except BaseException:
        if cython is not None:  # the generation failed or was interrupted: Cython is not left running
            _end(cython[1])
        failed = root / f"{entry.name}.failed-{time.time_ns()}"
        try:
            os.replace(tmp, failed)
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    for old in root.glob(f"{entry.name}.failed-*"):  # a success makes earlier failures of this key moot
        shutil.rmtree(old, ignore_errors=True)


def _record_timings(folder: Path, stages: dict) -> None:
    """Log the build's stages and keep them in the entry (``myoforge compile --timings`` prints them).
    ``write_sources`` may have left the generator's own stages there (under "generate")."""
    path = folder / TIMINGS
    try:
        recorded = json.loads(path.read_text()) if path.exists() else {}
    except (OSError, ValueError):
        recorded = {}
    recorded.update({"build": stages})
    for stage, seconds in stages.items():
        log.debug("build %s: %.3f s", stage, seconds)
    path.write_text(json.dumps(recorded, indent=1) + "\n")


def build_timings(module) -> dict:
    """The stage times of the build that made ``module``'s cache entry: ``{"generate": {stage: s},
    "build": {"generate": s, "compile": s, "verify import": s}}`` (empty where none were kept)."""
    path = Path(module.__file__).parent / TIMINGS
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


LITTER = (".failed-", ".stale-", ".bad-", ".tmp-")


def _lock_free(lock: Path) -> bool:
    try:
        with open(lock, "a") as f:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            fcntl.flock(f, fcntl.LOCK_UN)
        return True
    except OSError:
        return False


def _size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def cache_report() -> dict:
    """What is in the cache: entries, their size, and leftovers by kind."""
    root = cache_dir()
    out = {"path": str(root), "entries": 0, "entry_bytes": 0, "litter": {k.strip(".-"): 0 for k in LITTER},
           "litter_bytes": 0, "locks": 0}
    if not root.exists():
        return out
    for p in root.iterdir():
        kind = next((k for k in LITTER if k in p.name), None)
        if kind is not None:
            out["litter"][kind.strip(".-")] += 1
            out["litter_bytes"] += _size(p)
        elif p.suffix == ".lock":
            out["locks"] += 1
        elif p.is_dir():
            out["entries"] += 1
            out["entry_bytes"] += _size(p)
    return out


def clean_cache(everything: bool = False) -> list[str]:
    """Remove leftovers (failed, stale, quarantined and abandoned temporary builds, free locks); with
    ``everything``, every entry too.  A build in progress (its lock held) is left alone.  Returns the names removed."""
    root = cache_dir()
    removed = []
    if not root.exists():
        return removed
    for p in sorted(root.iterdir()):
        key = p.name.split(".", 1)[0]
        lock = root / f"{key}.lock"
        busy = lock.exists() and not _lock_free(lock)
        is_litter = any(k in p.name for k in LITTER)
        if busy and (".tmp-" in p.name or p.name == key):
            continue
        if is_litter or (everything and p.is_dir()):
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() else p.unlink(missing_ok=True)
            removed.append(p.name)
    for lock in root.glob("*.lock"):
        key = lock.name[:-5]
        if (everything or not (root / key).exists()) and _lock_free(lock):
            lock.unlink(missing_ok=True)
            removed.append(lock.name)
    return removed
