"""Stage 5: generated sources -> compiled, imported extension module, with a cache.

Cache key = SHA-256 of everything that changes the binary: the model file(s)
bytes, the options (inputs, parameters, outputs, passes), the generator's own
source, the compiler's version and flags, the Python ABI and the Cython
version.  Nothing else.

Concurrency: a build claims ``<key>.lock`` with ``fcntl.flock``; it builds in
a temporary folder and ``os.replace``-s it to ``<key>/`` only when the module
imported; a failed build is moved aside to ``<key>.failed-*`` and never seen
as an entry.  A second process waiting on the lock finds the finished entry.
"""
from __future__ import annotations

import fcntl
import hashlib
import importlib.machinery
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import time
from functools import lru_cache
from pathlib import Path

from .errors import CompileError

GENERATOR_VERSION = "0.1.0"
DEFAULT_KERNEL_CFLAGS = (
    "-O3", "-march=native", "-fno-math-errno", "-ffp-contract=off", "-fopenmp-simd",
    "-DMYOFORGE_SIMD_MATH",
)
DEFAULT_WRAPPER_CFLAGS = ("-O1",)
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
    for f in sorted(root.rglob("*.py")):
        h.update(f.relative_to(root).as_posix().encode())
        h.update(f.read_bytes())
    return h.hexdigest()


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
    }, sort_keys=True).encode())
    return h.hexdigest()


def _run(cmd, cwd):
    try:
        proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=600)
    except FileNotFoundError as exc:
        raise CompileError(f"cannot run {cmd[0]}: {exc}", cmd) from None
    except subprocess.TimeoutExpired:
        raise CompileError("compilation timed out", cmd) from None
    return proc


def compile_extension(build: Path, module_name: str, kernel_c: str, wrapper_pyx: str) -> Path:
    """Cythonize and compile sources in ``build``; return the extension's path."""
    py_include = sysconfig.get_paths()["include"]
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    cc = compiler()
    cython_cmd = [sys.executable, "-m", "cython", "-3", "--fast-fail", wrapper_pyx, "-o", f"{module_name}_wrap.c"]
    proc = _run(cython_cmd, build)
    if proc.returncode != 0:
        raise CompileError("Cython failed on the generated wrapper", cython_cmd, proc.stdout + proc.stderr)
    objs = []
    jobs = []
    for src, flags in ((kernel_c, kernel_cflags()), (f"{module_name}_wrap.c", DEFAULT_WRAPPER_CFLAGS)):
        obj = Path(src).with_suffix(".o").name
        cmd = [cc, "-c", "-fPIC", *flags, f"-I{py_include}", "-I.", src, "-o", obj]
        jobs.append((cmd, subprocess.Popen(cmd, cwd=build, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)))
        objs.append(obj)
    for cmd, p in jobs:
        out, _ = p.communicate()
        if p.returncode != 0:
            raise CompileError("the C compiler failed on generated code", cmd, out)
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


def build_cached(key: str, module_name: str, write_sources) -> object:
    """Return the module for ``key`` from the cache, building it on a miss.

    ``write_sources(folder) -> (kernel_c_name, wrapper_pyx_name)`` writes the
    generated files; it is called only on a miss.
    """
    if key in _loaded:
        return _loaded[key]
    root = cache_dir()
    root.mkdir(parents=True, exist_ok=True)
    entry = root / key
    suffix = sysconfig.get_config_var("EXT_SUFFIX") or ".so"
    so = entry / f"{module_name}{suffix}"
    if not so.exists():
        with open(root / f"{key}.lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            try:
                if not so.exists():
                    _build_entry(root, entry, module_name, write_sources)
            finally:
                fcntl.flock(lock, fcntl.LOCK_UN)
    module = import_extension(module_name, so)
    _loaded[key] = module
    return module


def _build_entry(root: Path, entry: Path, module_name: str, write_sources):
    tmp = Path(tempfile.mkdtemp(prefix=f"{entry.name}.tmp-", dir=root))
    try:
        kernel_c, wrapper_pyx = write_sources(tmp)
        so = compile_extension(tmp, module_name, kernel_c, wrapper_pyx)
        for f in tmp.glob("*.o"):
            f.unlink()
        if entry.exists():  # a stale, incomplete folder: move it aside first
            shutil.move(str(entry), str(root / f"{entry.name}.stale-{time.time_ns()}"))
        os.replace(tmp, entry)
    except BaseException:
        failed = root / f"{entry.name}.failed-{time.time_ns()}"
        try:
            os.replace(tmp, failed)
        except OSError:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
