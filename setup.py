# The C extension is declared here because pyproject.toml has no table for it yet.
from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "bilateral._rt",
            sources=["rt_ext/module.c", "rt_ext/module_spec.c", "rt_ext/module_loop.c",
                     "rt_ext/module_realtime.c", "rt_ext/module_plant.c", "rt_ext/controller.c",
                     "rt_ext/plant.c", "rt_ext/plant_only.c", "rt_ext/loop.c", "rt_ext/ring.c",
                     "rt_ext/rt.c", "rt_ext/can_driver.c"],
            include_dirs=["rt_ext"],
            depends=["rt_ext/bilateral_rt.h", "rt_ext/sim.h", "rt_ext/rt.h", "rt_ext/can_driver.h",
                     "rt_ext/module.h"],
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
