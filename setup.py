"""Build hook for the one compiled module: the dual-tree distance kernel.

Everything else about the package lives in pyproject.toml; setuptools reads the
C extension from here because pyproject ext-modules are still experimental.
"""
from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "clearance.server.native._native",
            sources=["server/native/_native.c"],
            depends=["server/native/_wire.h", "server/native/_kinematics.h"],  # included by _native.c
            extra_compile_args=["-O3", "-std=c99"],
        )
    ]
)
