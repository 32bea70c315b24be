"""Package build: the bundled models' kernels are generated inside build_ext.

Generation runs only when extensions are built (not for metadata), into the
build tree; see build_hooks/bundled.py.
"""
import os
import sys

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)


def _find_include(*names):
    """The first include root holding all of ``names`` (relative header paths), or None."""
    roots = [os.environ.get("SUNDIALS_DIR", "") + "/include", "/usr/include", "/usr/local/include"]
    if os.environ.get("CONDA_PREFIX"):
        roots.append(os.environ["CONDA_PREFIX"] + "/include")
    for root in roots:
        if all(os.path.exists(os.path.join(root, n)) for n in names):
            return root
    return None


def cvode_extension(abi_dir, cflags):
    """The optional CVODE + KLU backend, if SUNDIALS (with KLU) is installed (Debian: libsundials-dev)."""
    sundials = _find_include("cvode/cvode.h", "sunlinsol/sunlinsol_klu.h")
    klu = _find_include("suitesparse/klu.h")
    if sundials is None or klu is None or os.environ.get("MYOFORGE_NO_CVODE"):
        print("myoforge build: SUNDIALS with KLU not found; building without the CVODE backend", flush=True)
        return None
    # CVODES is CVODE with forward sensitivities (Debian ships it in the same package); the one solver source
    # builds against either, and only the CVODES build can integrate sensitivities
    cvodes = _find_include("cvodes/cvodes.h") == sundials and not os.environ.get("MYOFORGE_NO_CVODES")
    print(f"myoforge build: {'CVODES' if cvodes else 'CVODE (no sensitivities)'} + KLU backend from {sundials}",
          flush=True)
    return Extension(
        "myoforge.runtime._cvode",
        ["runtime/_cvode.pyx", "runtime/cvode_solver.c", "runtime/cvode_vector.c"],
        include_dirs=["runtime", abi_dir, sundials, os.path.join(klu, "suitesparse")],
        libraries=["sundials_cvodes" if cvodes else "sundials_cvode", "sundials_nvecserial",
                   "sundials_sunmatrixsparse", "sundials_sunlinsolklu", "klu"],
        define_macros=[("MF_CVODES", "1")] if cvodes else [],
        # the kernels' flags: cvode_vector.c's loops vectorised, no FMA contraction (-ffp-contract=off)
        extra_compile_args=[*cflags, "-fno-wrapv"],
    )


class BuildKernels(build_ext):
    """build_ext whose extensions are generated: the bundled kernels, the material law and the integrators,
    cythonized into the build tree.  They are put in place before build_ext's own finalize_options, which
    then prepares them as it does any distribution's extensions."""

    def finalize_options(self):
        from Cython.Build import cythonize

        from build_hooks.bundled import generate_abi, generate_bundled, generate_material, load_codegen

        self.set_undefined_options("build", ("build_temp", "build_temp"))
        codegen = load_codegen()
        gen_dir = os.path.join(os.path.abspath(self.build_temp), "myoforge-generated")
        # the kernels' function types for the runtime's integrators, from codegen/abi.py (never copied by hand)
        abi_dir = generate_abi(os.path.join(gen_dir, "abi"))
        exts = []
        for name, sources in generate_bundled(gen_dir):
            exts.append(Extension(
                name, sources,
                include_dirs=[os.path.dirname(sources[0])],
                # Python's own CFLAGS, which setuptools puts first, carry -fwrapv: with it gcc cannot treat the
                # batch loops' y[j*n + c] as affine and leaves them scalar ("no vectype for stmt")
                extra_compile_args=[*codegen.build.kernel_cflags(), "-fno-wrapv"],
                libraries=["mvec", "m"],
            ))
        # the mechanics' constitutive law, derived with sympy and printed by our generator
        mat_c = generate_material(os.path.join(gen_dir, "material"))
        mat_dir = os.path.dirname(mat_c)
        exts.append(Extension(
            "myoforge.runtime._material", ["runtime/_material.pyx"],
            include_dirs=[mat_dir], extra_compile_args=["-O2"],
        ))
        # added after cythonize: Cython caches a .pyx file's distutils settings per process and merges the
        # extra sources of a second call into them, and an editable install finalizes build_ext twice (two
        # build folders), so the material law was linked twice and the optional _material silently dropped
        after_cythonize = {"myoforge.runtime._material": [mat_c]}
        # every kernel module's NumPy-facing functions, compiled once (codegen/printers/cython.py)
        exts.append(Extension(
            "myoforge.codegen._binding", ["codegen/_binding.pyx"], include_dirs=[abi_dir], extra_compile_args=["-O2"],
        ))
        exts.append(Extension(
            "myoforge.runtime._batch", ["runtime/_batch.pyx", "runtime/batch_solver.c"],
            # the kernels' flags: the Newton loops' vector work vectorised (-O2 left every loop scalar), no FMA
            # contraction (-ffp-contract=off), so the same bits as before
            include_dirs=["runtime", abi_dir], extra_compile_args=[*codegen.build.kernel_cflags(), "-fno-wrapv"],
        ))
        exts.append(Extension(
            # the kernels' flags too: the diffusion step's loops over the nodes vectorised, no FMA contraction, so
            # the same bits as the NumPy step it replaces
            "myoforge.runtime._fibre_step", ["runtime/_fibre_step.pyx"],
            extra_compile_args=[*codegen.build.kernel_cflags(), "-fno-wrapv"],
        ))
        cvode = cvode_extension(abi_dir, codegen.build.kernel_cflags())
        if cvode is not None:
            exts.append(cvode)
        exts = cythonize(exts, language_level=3, quiet=True, include_path=[abi_dir],
                         build_dir=os.path.join(gen_dir, "cython"))
        for ext in exts:
            ext.sources += after_cythonize.get(ext.name, [])
            # cythonize drops ``optional``: the generated material kernel may fail to build (the mechanics then
            # uses its NumPy law); the kernels and integrators may not
            ext.optional = ext.name == "myoforge.runtime._material"
        self.distribution.ext_modules = exts
        super().finalize_options()


setup(
    # A placeholder so setuptools knows the wheel holds extensions; BuildKernels replaces it.
    ext_modules=[Extension("myoforge.models._placeholder", sources=[])],
    cmdclass={"build_ext": BuildKernels},
)
