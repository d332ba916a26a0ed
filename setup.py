"""Compiled fast paths (C extensions); everything else is in pyproject.toml.

Each extension is optional: when it cannot be built (no C compiler, no Python headers) the install
still succeeds and the package runs its pure-Python path, which the tests prove equal bit for bit.
``-ffp-contract=off``: no fused multiply-add, so every product and sum rounds as Python's does.
"""

from setuptools import Extension, setup

_FLAGS = ["-O2", "-ffp-contract=off", "-fno-fast-math", "-std=c11"]

setup(
    ext_modules=[
        Extension("controller._native", ["controller/_native.c"], extra_compile_args=_FLAGS, optional=True),
        Extension("fmu_plant._native", ["fmu_plant/_native.c"], extra_compile_args=_FLAGS, optional=True),
        Extension(
            "bridge.protocol._native", ["bridge/protocol/_native.c"], extra_compile_args=_FLAGS, optional=True
        ),
        Extension(
            "bridge.transport._native",
            ["bridge/transport/_native.c"],
            extra_compile_args=_FLAGS,
            optional=True,
        ),
    ]
)
