"""The extension is the one thing pyproject.toml cannot declare: it is built from generated/."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "bellowpair._bellowpair",
            sources=["src/bellowpair/_bellowpair.c", "generated/bellowpair_gen.c"],
            include_dirs=["generated"],
            # The headers carry the function table and the model hash: a change must rebuild.
            depends=["generated/bellowpair_gen.h", "generated/bellowpair_registry.h",
                     "src/bellowpair/_dopri5.h"],
            # -ffp-contract=off: no fused multiply-adds, so the generated cycle rounds every
            # operation as Python does (bit-for-bit the host's Python path; gcc fuses by
            # default where the target has FMA, e.g. aarch64).
            extra_compile_args=["-O2", "-Wall", "-Wextra", "-Wno-unused-parameter",
                                "-ffp-contract=off"],
        )
    ],
    # Keep setuptools' intermediate files apart from the project's outputs in build/.
    options={"build": {"build_base": "build/setuptools"}},
)
