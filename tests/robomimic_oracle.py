"""Run robomimic's own data scripts as a test oracle.

robomimic's data scripts import, at module level, packages for features they do not use here (torchvision's
transforms, diffusers' EMA, matplotlib's plots). torchvision cannot be installed beside the pinned CPU torch, so
those three are replaced by import-only stubs: any attribute access on them fails loudly, so a script that really
used one would not pass silently.

    python -m tests.robomimic_oracle SCRIPT [ARGS...]      SCRIPT: dataset_states_to_obs, get_dataset_info,
                                                            conversion/convert_robosuite
    python -m tests.robomimic_oracle --batch JOBS.json     several runs, [[SCRIPT, ARGS...], ...], one import
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import json
import runpy
import sys
import types
from pathlib import Path

STUBBED = ("torchvision", "diffusers", "matplotlib")


class _StubModule(types.ModuleType):
    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        # classes and functions named at import time (from x import Y) resolve to inert placeholders;
        # calling one means the script really needs the package
        return _Placeholder(f"{self.__name__}.{name}")


class _Placeholder:
    def __init__(self, qualname: str) -> None:
        self._qualname = qualname

    def __call__(self, *args, **kwargs):
        raise RuntimeError(f"{self._qualname} is an import-only stub in the robomimic oracle")

    def __getattr__(self, name: str):
        if name.startswith("__"):
            raise AttributeError(name)
        return _Placeholder(f"{self._qualname}.{name}")

    def __mro_entries__(self, bases):
        return (object,)


class _StubFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    def find_spec(self, fullname, path, target=None):
        if fullname.split(".")[0] in STUBBED:
            return importlib.machinery.ModuleSpec(fullname, self, is_package=True)
        return None

    def create_module(self, spec):
        mod = _StubModule(spec.name)
        mod.__path__ = []
        return mod

    def exec_module(self, module):
        pass


def install_stubs() -> None:
    for name in STUBBED:
        try:
            __import__(name)
        except Exception:
            sys.modules.pop(name, None)
        else:
            continue
    if not any(isinstance(f, _StubFinder) for f in sys.meta_path):
        sys.meta_path.insert(0, _StubFinder())


def script_path(name: str) -> Path:
    import robomimic

    path = Path(robomimic.__file__).parent / "scripts" / f"{name}.py"
    if not path.is_file():
        raise SystemExit(f"robomimic has no script {name}")
    return path


def run_script(argv: list[str]) -> None:
    path = script_path(argv[0])
    saved = sys.argv
    sys.argv = [str(path), *argv[1:]]
    try:
        runpy.run_path(str(path), run_name="__main__")
    finally:
        sys.argv = saved


def main(argv: list[str]) -> None:
    install_stubs()
    jobs = json.loads(Path(argv[1]).read_text()) if argv[0] == "--batch" else [argv]
    for job in jobs:  # robosuite and robomimic imported once for all of them
        run_script(job)


if __name__ == "__main__":
    main(sys.argv[1:])
