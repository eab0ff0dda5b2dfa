"""Builds the extractor's compiled kernel (services/extractor/_csskernel.c) on install;
everything else about the package is in pyproject.toml."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "services.extractor._csskernel",
            ["services/extractor/_csskernel.c"],
            extra_compile_args=["-O3", "-std=c11"],
        )
    ]
)
