"""Build hook: the fused CPU kernels (nerf/kernels/csrc) compiled at install time, where it works.

Everything else about the package is in pyproject.toml. Where torch imports in the build (``pip
install --no-build-isolation .`` into an environment that has torch), each extension of
``nerf.kernels.extensions.EXTENSIONS`` becomes the module ``nerf.kernels.NAME``, built by
``torch.utils.cpp_extension`` with the flags of the first-use build, and ``prebuilt.json`` beside
it records what it was built for (``prebuilt_key``: torch, Python, CPU, source); nerflab loads it
only where all of them match and builds on first use otherwise. pip's default isolated build has
no torch (and one installed there would not be the torch nerflab runs with), so that wheel carries
the sources only, as does an editable install (its sources change) and ``NERFLAB_BUILD_KERNELS=0``.
A failed compile warns and leaves that kernel to the first-use build: the install still succeeds.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

from setuptools import setup

HERE = Path(__file__).resolve().parent
CSRC = Path("nerf") / "kernels" / "csrc"  # relative: setuptools wants relative source paths


def kernel_tools():
    """``(nerf.kernels.extensions, torch.utils.cpp_extension)``, or None where the kernels are not
    to be built here (no torch in this build, or ``NERFLAB_BUILD_KERNELS=0``), with the reason."""
    if os.environ.get("NERFLAB_BUILD_KERNELS", "1") == "0":
        return None, "NERFLAB_BUILD_KERNELS=0"
    if "editable_wheel" in sys.argv:  # how setuptools' build backend runs an editable install
        return None, "an editable install, whose sources change"
    try:
        from torch.utils import cpp_extension
    except ImportError:
        return None, "torch does not import in this build (pip's isolated build has none)"
    sys.path.insert(0, str(HERE))
    from nerf.kernels import extensions

    return (extensions, cpp_extension), ""


def make_build_ext(extensions, cpp_extension):
    """A ``build_ext`` that builds the kernels with torch's BuildExtension, skips them in an
    editable install, tolerates a failed compile, and writes ``prebuilt.json`` of what it built."""

    class BuildKernels(cpp_extension.BuildExtension):
        def run(self):
            if getattr(self, "editable_mode", False) or self.inplace:
                print("nerflab: editable install, the kernels are built on first use")
                return
            self.built: list[str] = []
            self.parallel = None  # one at a time: BuildExtension's ninja file is per build folder
            super().run()
            record = {
                ext.name: extensions.prebuilt_key(
                    ext.name, HERE / CSRC / ext.source, ext.cflags, ext.ldflags
                )
                for ext in extensions.EXTENSIONS
                if ext.name in self.built
            }
            out = Path(self.build_lib) / "nerf" / "kernels" / extensions.PREBUILT_FILE
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
            print(f"nerflab: kernels built at install time: {sorted(record) or 'none'}")

        def build_extension(self, ext):
            name = ext.name.rsplit(".", 1)[-1]
            try:
                super().build_extension(ext)
            except Exception as e:  # a compiler error: that kernel is built on first use instead
                print(f"nerflab: warning: {name} not built at install time ({e})", file=sys.stderr)
            else:
                self.built.append(name)

    return BuildKernels


def kernel_build() -> dict:
    """The ``setup()`` arguments that build the kernels here; empty where they are not built."""
    tools, why = kernel_tools()
    if tools is None:
        print(f"nerflab: kernels not built at install time ({why}); built on first use")
        return {}
    extensions, cpp_extension = tools
    modules = [
        cpp_extension.CppExtension(
            f"nerf.kernels.{ext.name}",
            [str(CSRC / ext.source)],
            extra_compile_args=list(ext.cflags),
            extra_link_args=list(ext.ldflags),
        )
        for ext in extensions.EXTENSIONS
    ]
    return {"ext_modules": modules, "cmdclass": {"build_ext": make_build_ext(*tools)}}


setup(**kernel_build())
