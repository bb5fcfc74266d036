"""The one compiled part of the package, the inner loops of the feeder vision (vision/_kernels.c); everything
else is declared in pyproject.toml. gcc and the Python headers come from scripts/setup.sh."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "vision._kernels",
            sources=["vision/_kernels.c"],
            # No fused multiply-adds: the loops round as the numpy arithmetic they replace.
            extra_compile_args=["-O3", "-ffp-contract=off"],
        )
    ]
)
