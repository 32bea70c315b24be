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
