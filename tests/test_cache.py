"""The kernel cache: keys, hits, concurrency and failed builds."""
import multiprocessing as mp
import os
from pathlib import Path

import pytest

from myoforge.codegen import CompileError, build, compile_model
from myoforge.codegen.pipeline import model_files, options_of

HERE = Path(__file__).parent
MODEL = HERE / "models" / "hh_small.cellml"


def _key(**kw):
    roles = dict(inputs=["membrane/i_stim"], parameters=[], outputs=[], passes=["fold_constants"])
    roles.update(kw)
    return build.cache_key(model_files(MODEL), options_of(roles["inputs"], roles["parameters"], roles["outputs"], roles["passes"]))


def test_equal_inputs_equal_keys():
    assert _key() == _key()


@pytest.mark.parametrize("change", [dict(inputs=[]), dict(parameters=["membrane/g"]), dict(outputs=["membrane/i_K"]),
                                    dict(passes=["fold_constants", "cse"])])
def test_changed_option_changes_key(change):
    assert _key(**change) != _key()


def test_changed_file_or_flags_change_key(tmp_path, monkeypatch):
    copy = tmp_path / "m.cellml"
    copy.write_text(MODEL.read_text())
    base = build.cache_key([copy], {})
    copy.write_text(MODEL.read_text().replace('initial_value="-65"', 'initial_value="-64"'))
    assert build.cache_key([copy], {}) != base
    monkeypatch.setenv("MYOFORGE_CFLAGS", "-O2")
    copy.write_text(MODEL.read_text())
    assert build.cache_key([copy], {}) != base


def _compile_in_child(cache, queue):
    os.environ["MYOFORGE_CACHE_DIR"] = cache
    m = compile_model(MODEL, inputs=["membrane/i_stim"], parameters=["membrane/g"])
    queue.put(m.__file__)


def test_two_processes_compile_at_once(tmp_path):
    cache = str(tmp_path / "cache")
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_compile_in_child, args=(cache, q)) for _ in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(300)
        assert p.exitcode == 0
    files = {q.get(timeout=5), q.get(timeout=5)}
    assert len(files) == 1  # both imported the same, single entry
    entries = [d for d in Path(cache).iterdir() if d.is_dir()]
    assert len(entries) == 1 and not any(".tmp-" in d.name or ".failed-" in d.name for d in Path(cache).iterdir())


def test_cache_hit_does_not_regenerate(tmp_path, monkeypatch):
    monkeypatch.setenv("MYOFORGE_CACHE_DIR", str(tmp_path))
    compile_model(MODEL, inputs=["membrane/i_stim"])
    build._loaded.clear()  # as a new process would

    def no_generation(*a, **k):
        raise AssertionError("a cache hit must not regenerate")

    import myoforge.codegen.pipeline as pipeline

    monkeypatch.setattr(pipeline, "generate", no_generation)
    m = compile_model(MODEL, inputs=["membrane/i_stim"])
    assert m.N_STATES == 2
    assert len([d for d in tmp_path.iterdir() if d.is_dir()]) == 1


def test_failed_compile_leaves_no_entry(tmp_path, monkeypatch):
    monkeypatch.setenv("MYOFORGE_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("MYOFORGE_CFLAGS", "-O2 -fno-such-flag-exists")
    with pytest.raises(CompileError) as info:
        compile_model(MODEL, inputs=["membrane/i_stim"])
    assert "-fno-such-flag-exists" in str(info.value) and info.value.output
    dirs = [d.name for d in tmp_path.iterdir() if d.is_dir()]
    assert all(".failed-" in d for d in dirs)


# -- a damaged cache heals itself (hardening issue, item 2) -------------------------------------------

def _entry(cache):
    entries = [d for d in Path(cache).iterdir() if d.is_dir() and "." not in d.name]
    assert len(entries) == 1
    return entries[0], next(entries[0].glob("*.so"))


def _run_child(code, cache):
    import subprocess
    import sys

    env = {**os.environ, "MYOFORGE_CACHE_DIR": str(cache)}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=600)


COMPILE_AND_RUN = (f"from myoforge.codegen import compile_model\nimport numpy as np\n"
                   f"m = compile_model({str(MODEL)!r}, inputs=['membrane/i_stim'])\n"
                   "print(m.rhs(0.0, np.array([-65.0, 0.3]), m.default_parameters(), np.array([5.0]))[0])\n")


@pytest.mark.parametrize("damage", ["truncated", "random"])  # an empty .so fails to import like a random one
def test_a_damaged_cached_module_is_quarantined_and_rebuilt(tmp_path, damage):
    """A truncated .so used to kill the process with SIGBUS; an empty or random one gave an ImportError
    on every later run.  Now each run after the damage gets the right answer, and the damaged entry is
    moved aside (.bad-*)."""
    first = _run_child(COMPILE_AND_RUN, tmp_path)
    assert first.returncode == 0, first.stderr
    entry, so = _entry(tmp_path)
    data = so.read_bytes()
    so.write_bytes({"truncated": data[: len(data) // 3], "empty": b"", "random": os.urandom(len(data))}[damage])
    for _ in range(2):
        again = _run_child(COMPILE_AND_RUN, tmp_path)
        assert again.returncode == 0, again.stderr
        assert again.stdout == first.stdout
    assert len(list(tmp_path.glob("*.bad-*"))) == 1
    assert _entry(tmp_path)[1].read_bytes() != b""


def test_a_module_that_cannot_import_is_never_installed(tmp_path, monkeypatch):
    """MYOFORGE_CFLAGS with -fprofile-arcs links a module with an undefined gcov symbol: the build imports
    it in a child first and refuses to install it."""
    monkeypatch.setenv("MYOFORGE_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("MYOFORGE_CFLAGS", "-O1 -fprofile-arcs")
    with pytest.raises(CompileError, match="does not import") as info:
        compile_model(MODEL, inputs=["membrane/i_stim"])
    assert "gcov" in str(info.value)
    assert not [d for d in tmp_path.iterdir() if d.is_dir() and "." not in d.name]


def test_equal_files_under_two_names_are_two_entries_built_once(tmp_path, monkeypatch):
    monkeypatch.setenv("MYOFORGE_CACHE_DIR", str(tmp_path / "cache"))
    a, b = tmp_path / "a.cellml", tmp_path / "b.cellml"
    a.write_text(MODEL.read_text())
    b.write_text(MODEL.read_text())
    for _ in range(2):
        for f in (a, b):
            build._loaded.clear()
            compile_model(f)
    names = sorted(p.name for p in (tmp_path / "cache").iterdir() if not p.name.endswith(".lock"))
    assert len(names) == 2 and not [n for n in names if "." in n], names


def test_the_key_holds_the_library_versions_and_the_cpu(monkeypatch):
    base = _key()
    monkeypatch.setattr(build, "_version", lambda dist: "0.0-other")
    assert _key() != base
    monkeypatch.undo()
    monkeypatch.setattr(build, "host_cpu", lambda: "another-cpu")
    assert _key() != base


def test_cache_info_and_clean(tmp_path, monkeypatch):
    from myoforge.cli import main

    monkeypatch.setenv("MYOFORGE_CACHE_DIR", str(tmp_path))
    build._loaded.clear()
    compile_model(MODEL, inputs=["membrane/i_stim"])
    for litter in ("k.failed-1", "k.stale-2", "k.bad-3", "k.tmp-abc"):
        (tmp_path / litter).mkdir()
        (tmp_path / litter / "x.c").write_text("junk")
    (tmp_path / "k.lock").write_text("")
    r = build.cache_report()
    assert r["entries"] == 1 and sum(r["litter"].values()) == 4
    assert main(["cache", "info"]) == 0
    assert main(["cache", "clean"]) == 0
    left = sorted(p.name for p in tmp_path.iterdir())
    assert len([n for n in left if not n.endswith(".lock")]) == 1 and "k.lock" not in left
    assert main(["cache", "clean", "--all"]) == 0
    assert not [p for p in tmp_path.iterdir()]


def _processes_with(fragment: str) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if fragment in (d / "cmdline").read_bytes().decode(errors="replace"):
                    out.append(int(d.name))
            except OSError:
                pass
    return out


@pytest.mark.skipif(not Path("/proc").exists(), reason="needs /proc to look for compiler processes")
def test_a_terminated_compile_leaves_no_compiler_running(tmp_path):
    """SIGTERM to `myoforge compile` while gcc runs: the compiler processes (driver and cc1) end with it."""
    import signal
    import subprocess
    import sys
    import time

    model = tmp_path / "br_term.cellml"
    model.write_text((HERE / "models" / "beeler_reuter_1977.cellml").read_text())
    env = {**os.environ, "MYOFORGE_CACHE_DIR": str(tmp_path / "cache")}
    proc = subprocess.Popen([sys.executable, "-m", "myoforge", "compile", str(model)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t0 = time.time()
    while not [p for p in _processes_with("br_term_") if p != proc.pid] and time.time() - t0 < 240:
        if proc.poll() is not None:
            pytest.skip("the compile finished before a compiler process was seen")
        time.sleep(0.02)
    assert [p for p in _processes_with("br_term_") if p != proc.pid], "no compiler process was seen"
    proc.send_signal(signal.SIGTERM)
    proc.wait(60)
    time.sleep(0.5)
    assert _processes_with("br_term_") == []
    assert not list((tmp_path / "cache").glob("*.tmp-*")) or proc.returncode != 0


def _processes_with(marker: str) -> list[int]:
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if marker.encode() in (d / "cmdline").read_bytes():
                    found.append(int(d.name))
            except OSError:
                pass
    return found


def _kill_9_leaves_no_compiler(tmp_path, command, model_folder):
    """Run ``command`` with a stand-in compiler whose child plays cc1 (a grandchild, as cc1 is under the gcc
    driver); kill -9 it once the child runs; assert the child is gone within seconds."""
    import signal
    import subprocess
    import sys
    import time
    import uuid

    marker = f"mf-fake-cc1-{uuid.uuid4().hex}"
    cc = tmp_path / "slow-cc"
    cc.write_text(f'#!/bin/sh\ncase "$1" in --version) exec gcc "$@";; esac\n'  # the cache key asks its version
                  f'"{sys.executable}" -c "import time; time.sleep(300)" {marker} &\nwait\n')
    cc.chmod(0o755)
    model_folder.mkdir(exist_ok=True)
    (model_folder / "hh_kill.cellml").write_text(MODEL.read_text())
    env = dict(os.environ, CC=str(cc), MYOFORGE_CACHE_DIR=str(tmp_path / "cache"))
    proc = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.time() + 120
        while not _processes_with(marker) and time.time() < deadline and proc.poll() is None:
            time.sleep(0.2)
        assert _processes_with(marker), "the stand-in compiler never started"
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        deadline = time.time() + 15
        while _processes_with(marker) and time.time() < deadline:
            time.sleep(0.2)
        assert not _processes_with(marker), "a compiler process outlived the killed process"
    finally:
        proc.kill()
        for pid in _processes_with(marker):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.skipif(not Path("/proc").exists(), reason="needs /proc")
def test_kill_9_during_a_compile_leaves_no_compiler_running(tmp_path):
    """Hardening item 4: killing the process that builds left gcc's cc1 running."""
    import sys

    model = tmp_path / "models" / "hh_kill.cellml"
    _kill_9_leaves_no_compiler(tmp_path, [sys.executable, "-c", f"from myoforge.codegen import compile_model; "
                                          f"compile_model({str(model)!r})"], model.parent)


@pytest.mark.skipif(not Path("/proc").exists(), reason="needs /proc")
def test_kill_9_of_check_ends_its_workers_and_their_compilers(tmp_path):
    """Hardening item 4: killing ``myoforge check`` left its workers, and their gcc, running."""
    import sys

    folder = tmp_path / "models"
    _kill_9_leaves_no_compiler(tmp_path, [sys.executable, "-m", "myoforge", "check", str(folder), "--quiet"], folder)


def test_a_cache_hit_imports_neither_sympy_nor_libcellml(tmp_path):
    """A hit costs a hash of the files and an import: the generator's heavy stages (and the wrapper printer,
    which would import sympy) are not imported by a process that only loads a built model."""
    import subprocess
    import sys

    code = ("import sys; from myoforge.codegen import compile_model; compile_model(sys.argv[1]); "
            "print(sorted(m for m in ('sympy', 'libcellml') if m in sys.modules))")
    env = dict(os.environ, MYOFORGE_CACHE_DIR=str(tmp_path))
    run = [sys.executable, "-c", code, str(MODEL)]
    subprocess.run(run, env=env, capture_output=True, text=True, check=True)  # the build
    assert len([d for d in tmp_path.iterdir() if d.is_dir()]) == 1
    hit = subprocess.run(run, env=env, capture_output=True, text=True, check=True).stdout.split("\n")[-2]
    assert hit == "[]"


def test_the_runtime_compiles_through_the_generators_api_in_a_child(tmp_path):
    """compile_in_child (a [murf] fast_model file) builds a cold model with the generator's API in a child
    process: the runtime process imports neither sympy nor libcellml, the entry is the one `myoforge compile`
    makes, and a generator's refusal comes back as the runtime's error with the generator's message."""
    import subprocess
    import sys

    code = ("import sys; from myoforge.runtime.kernels import compile_in_child; "
            "print(compile_in_child(sys.argv[1])); "
            "print(sorted(m for m in ('sympy', 'libcellml', 'myoforge.codegen') if m in sys.modules))")
    env = dict(os.environ, MYOFORGE_CACHE_DIR=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", code, str(MODEL)], env=env, capture_output=True, text=True,
                         check=True).stdout.splitlines()
    assert out[-1] == "[]"
    cli = subprocess.run([sys.executable, "-m", "myoforge", "compile", str(MODEL)], env=env, capture_output=True,
                         text=True, check=True).stdout.splitlines()
    assert out[-2] == cli[-1] and Path(cli[-1]).is_file()
    bad = tmp_path / "bad.cellml"
    bad.write_text("<model")
    from myoforge.runtime.errors import ModelNotFoundError
    from myoforge.runtime.kernels import compile_in_child

    with pytest.raises(ModelNotFoundError, match=r"cfg: \[murf\] fast_model: compiling .*bad.cellml failed: .*bad.cellml"):
        compile_in_child(bad, where="cfg: [murf] fast_model")


def test_a_read_only_cache_serves_what_it_holds_and_a_build_names_the_fix(tmp_path, monkeypatch):
    """A cache on a read-only file system (a shared or packaged cache) used to be unusable even for models it
    held ('[Errno 30] ... <key>.lock'): the lock is taken only to build."""
    import builtins
    import errno

    from myoforge.codegen.errors import CacheError

    monkeypatch.setenv("MYOFORGE_CACHE_DIR", str(tmp_path))
    build._loaded.clear()  # an earlier test's module would be a hit in memory, not in this cache
    compile_model(MODEL, inputs=["membrane/i_stim"])
    build._loaded.clear()  # as a new process would

    def read_only(file, mode="r", *args, **kwargs):
        if any(c in mode for c in "wax+"):
            raise OSError(errno.EROFS, "Read-only file system", str(file))
        return builtins.open(file, mode, *args, **kwargs)

    monkeypatch.setattr(build, "open", read_only, raising=False)
    assert compile_model(MODEL, inputs=["membrane/i_stim"]).N_STATES == 2
    with pytest.raises(CacheError, match=r"cannot be written \(Read-only file system\).*MYOFORGE_CACHE_DIR"):
        compile_model(MODEL, inputs=[])  # another key: a build
    assert not list(tmp_path.glob("*.tmp-*"))
