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


def test_the_binding_reads_every_kernel_of_the_abi():
    """codegen/_binding.pyx (compiled once, every module's NumPy-facing functions) takes each kernel's capsule."""
    from pathlib import Path

    text = (Path(__file__).parent.parent / "codegen" / "_binding.pyx").read_text()
    for k in abi.KERNELS:
        assert f'_pointer(caps, "{k.name}")' in text, k.name
        assert f"mf_{k.name}_fn" in text, k.name


def test_the_module_functions_check_their_arrays():
    """A wrong length or shape is a ValueError naming the argument, never a read past the end."""
    import numpy as np
    import pytest

    m = Kernel("shorten_fast").module
    y = m.initial_state()
    with pytest.raises(ValueError, match="y has length 55, expected 56"):
        m.rhs(0.0, y[:-1])
    with pytest.raises(ValueError, match="out has length 3"):
        m.rhs(0.0, y, out=np.empty(3))
    with pytest.raises(ValueError, match="p has length 1"):
        m.outputs(0.0, y, np.zeros(1))
    Y = np.repeat(y[:, None], 4, axis=1)
    P = np.repeat(m.default_parameters()[:, None], 4, axis=1)
    U = np.zeros((m.N_INPUTS, 4))
    with pytest.raises(ValueError, match="u must have shape"):
        m.rhs_batch(0.0, Y, P, U[:, :3])
    # and the checked call gives the point kernel's values, cell by cell (to round-off: the batch loop may
    # use the vector libm, whose exp differs from the scalar one in the last bits)
    f = m.rhs_batch(0.0, Y, P, U)
    ref = m.rhs(0.0, y, m.default_parameters(), np.zeros(m.N_INPUTS))
    assert np.allclose(f[:, 2], ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())


def test_a_module_from_an_older_build_is_refused_with_the_way_out():
    import pytest

    from myoforge.codegen._binding import install

    m = Kernel("shorten_fast").module
    meta = {k: v for k, v in m.METADATA.items() if k != "lu_nnz"}
    with pytest.raises(ImportError, match=r"old_kernels.*lacks lu_nnz.*myoforge cache clean"):
        install({"__name__": "old_kernels"}, m.c_functions(), meta)
