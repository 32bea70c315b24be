"""The kernel ABI has one source (codegen/abi.py): the generated module, its capsules and the runtime's
function types all come from it."""
import re

from myoforge.codegen import abi
from myoforge.runtime import Kernel


def test_every_kernel_is_exported_as_a_capsule():
    caps = Kernel("shorten_fast").module.c_functions()
    assert list(caps) == [k.name for k in abi.KERNELS]


def test_generated_header_declares_the_abi(tmp_path):
    from myoforge.codegen import generate

    src = generate(__import__("pathlib").Path(__file__).parent / "models" / "hh_small.cellml", module_name="abi_probe")
    declared = re.findall(r"^void (mf_abi_probe_\w+)\((.*)\);$", src.kernel_h, flags=re.M)
    assert [(n, a) for n, a in declared] == [(f"mf_abi_probe_{k.name}", k.args) for k in abi.KERNELS]


def test_runtime_types_match_the_abi():
    """The runtime header written by the build has a type per kernel with the kernel's parameter list."""
    h = abi.runtime_header()
    for k in abi.KERNELS:
        assert f"typedef void (*mf_{k.name}_fn)({k.plain_args()});" in h
    assert "restrict" not in h
    pxd = abi.runtime_pxd()
    assert pxd.count("ctypedef void (*mf_") == len(abi.KERNELS)
