"""The extension is the one thing pyproject.toml cannot declare: it is built from generated/."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "bellowpair._bellowpair",
            sources=["bellowpair/_bellowpair.c", "generated/bellowpair_gen.c"],
            include_dirs=["generated"],
            extra_compile_args=["-O2", "-Wall", "-Wextra", "-Wno-unused-parameter"],
        )
    ]
)
