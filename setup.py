# The C extension is declared here because pyproject.toml has no table for it yet.
from glob import glob

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "bilateral._rt",
            sources=sorted(glob("rt_ext/*.c")),
            include_dirs=["rt_ext"],
            depends=sorted(glob("rt_ext/*.h")),
            # Same IEEE arithmetic as the Python twin: no fused multiply-add, no fast-math.
            extra_compile_args=["-std=c11", "-O3", "-ffp-contract=off", "-fno-fast-math",
                                "-Wall", "-Wextra", "-Wno-missing-field-initializers",
                                # only PyInit__rt is exported: calls between the core's
                                # files stay direct instead of going through the PLT
                                "-fvisibility=hidden", "-flto"],
            extra_link_args=["-flto", "-O3"],
            libraries=["m", "pthread"],
        )
    ]
)
