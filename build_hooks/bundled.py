"""Build hook: generate the kernels of every model in ``cellml_models/models.toml``.

Called from ``setup.py``'s ``build_ext`` with the source tree's generator
(``codegen/`` loaded under a private name, see ``load_codegen``), so the package build and
on-demand compilation print exactly the same code.  Generated files go to the
build tree, never into the source tree.
"""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the build requirements bring tomli
    import tomli as tomllib

ROOT = Path(__file__).resolve().parent.parent


BUILD_NAME = "_myoforge_build_codegen"  # codegen/ under a private name: nothing poses as the myoforge package


def load_codegen():
    """Import the source tree's ``codegen/`` for the build, without installing the package.

    ``codegen`` uses only relative imports inside itself, so it loads as a
    top-level package of its own (``BUILD_NAME``); no ``myoforge`` package is
    faked in ``sys.modules``, and an installed myoforge is never touched."""
    if BUILD_NAME in sys.modules:
        return sys.modules[BUILD_NAME]
    spec = importlib.util.spec_from_file_location(
        BUILD_NAME, ROOT / "codegen" / "__init__.py", submodule_search_locations=[str(ROOT / "codegen")],
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules[BUILD_NAME] = mod
    spec.loader.exec_module(mod)
    return mod


def bundled_models() -> dict:
    with open(ROOT / "cellml_models" / "models.toml", "rb") as f:
        return tomllib.load(f)


def generate_bundled(out_dir: Path) -> list[tuple[str, list[str]]]:
    """Write sources for each bundled model; return [(extension name, sources)]."""
    codegen = load_codegen()
    out = []
    for name, spec in bundled_models().items():
        folder = Path(out_dir) / name
        stamp = folder / "stamp.txt"
        src_file = ROOT / "cellml_models" / spec["file"]
        key = codegen.build.cache_key([src_file], {k: spec.get(k, []) for k in ("inputs", "parameters", "outputs",
                                                                                 "roles")})
        if not (stamp.exists() and stamp.read_text() == key):
            print(f"myoforge build hook: generating kernels for {name} from {spec['file']}", flush=True)
            src = codegen.generate(src_file, spec.get("inputs", []), spec.get("parameters", []),
                                   spec.get("outputs", []), module_name=name,
                                   roles=[("cellml_models/models.toml", spec.get("roles", {}))])
            src.write(folder)
            stamp.write_text(key)
        out.append((f"myoforge.models.{name}", [str(folder / f"{name}.pyx"), str(folder / f"{name}_kernel.c")]))
    return out


def generate_abi(out_dir) -> str:
    """Write ``kernel_abi.h`` and ``kernel_abi.pxd`` (codegen/abi.py: the kernels' function types, for the
    runtime's C integrators and their wrappers) into ``out_dir``; return the folder."""
    import importlib

    load_codegen()
    abi = importlib.import_module(f"{BUILD_NAME}.abi")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for name, text in (("kernel_abi.h", abi.runtime_header()), ("kernel_abi.pxd", abi.runtime_pxd())):
        path = out_dir / name
        if not path.exists() or path.read_text() != text:  # unchanged: no rebuild of what includes it
            path.write_text(text)
    return str(out_dir)


def generate_material(out_dir) -> str:
    """Write the mechanics' material kernel (codegen/material.py) into ``out_dir``; return the .c path."""
    import hashlib
    import importlib

    load_codegen()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    c_file, stamp = out_dir / "material_thesis.c", out_dir / "stamp.txt"
    digest = hashlib.sha256(b"".join((ROOT / f).read_bytes() for f in
                                     ("codegen/material.py", "codegen/printers/c.py"))).hexdigest()
    if not (c_file.exists() and stamp.exists() and stamp.read_text() == digest):
        print("myoforge build hook: generating the mechanics material kernel", flush=True)
        src, header = importlib.import_module(f"{BUILD_NAME}.material").material_c_source("thesis")
        (out_dir / "material_thesis.h").write_text(header)
        c_file.write_text(src)
        stamp.write_text(digest)
    return str(c_file)
