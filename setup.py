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
            extra_compile_args=["-O2", "-Wall", "-Wextra", "-Wno-unused-parameter"],
        )
    ],
    # Keep setuptools' intermediate files apart from the project's outputs in build/.
    options={"build": {"build_base": "build/setuptools"}},
)
