"""Build hook for the one compiled module, clearance.server.native._native (its C units: server/native/*.c).

Everything else about the package lives in pyproject.toml; setuptools reads the
C extension from here because pyproject ext-modules are still experimental.
"""
import glob

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "clearance.server.native._native",
            sources=sorted(glob.glob("server/native/*.c")),
            depends=sorted(glob.glob("server/native/*.h")),
            # hidden: the units share symbols (solve_one, TreeType, ...) that no other module should see
            extra_compile_args=["-O3", "-std=c99", "-fvisibility=hidden"],
        )
    ]
)
