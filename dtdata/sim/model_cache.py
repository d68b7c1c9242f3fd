"""MuJoCo's compiled models kept on disk, so that no process compiles the same model twice.

A model is compiled once from its XML (on a process's first compile about 1.1 s for Lift or Can: MuJoCo decodes
every mesh and texture) and saved as MuJoCo's binary model (MJB); a later process with the same XML loads the
MJB instead (about 0.15 s). The key is the sha256 of MuJoCo's version, the XML and the bytes of every file the XML
loads (meshes, textures), so a changed asset or another MuJoCo compiles anew. A model loaded from its MJB is
MuJoCo's own round trip of the compiled one: the same arrays, bit for bit (tests/sim/test_model_cache.py).

- where: `$DTDATA_CACHE_DIR/mjb`, else `$XDG_CACHE_HOME/dtdata/mjb`, else `~/.cache/dtdata/mjb`;
- off: `DTDATA_MODEL_CACHE=0` (or `off`, `false`, `no`): every model is compiled, nothing is read or written;
- bounded: at most `DTDATA_MODEL_CACHE_MB` MiB (default 2048); past it the least recently used models go;
- safe: each model is written to a partial file and renamed into place (dtdata.io.atomic), so a reader sees a
  whole file or none, and concurrent writers of one model write the same bytes; a reader loads through a hard
  link of its own, so a file removed or replaced meanwhile is read whole or not at all. A file that does not
  load (a disk error, a file not written by dtdata) is removed and the model compiled again. A cache folder
  that cannot be written is not an error: the model is compiled as without the cache.

A process hashes each asset file once, and again when its size or modification time changes.
robosuite's `sim.model.get_xml()` is MuJoCo's mj_saveLastXML, which writes the last model MuJoCo compiled from
XML in the process (whatever model it is handed): a model from the cache had no compile, and any model is
stale once another is compiled. `guard_xml` gives each simulation built here a get_xml that compiles its own XML
again, copies the live model's values in and saves that: the text robosuite writes right after compiling it,
paid only when asked for. That is why the cache serves the env build (`make_env`) and recorded-model loads
(`restore_model`), which replay reads without asking for the XML, but not robosuite's hard resets: evaluate and
generate record each episode's XML right after one. (MuJoCo adds one difference by itself: the first decode
of a mesh file in a process writes its content_type attribute into that model's text, later ones do not; dtdata
records XML without them, sim.env.model_xml.)

XML whose assets are not all named by absolute paths (robosuite's always are) is compiled without the cache: its
assets' bytes could not be hashed.
"""

from __future__ import annotations

import contextlib
import hashlib
import logging
import os
import re
import tempfile
import time
import uuid
import weakref
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dtdata.io.atomic import atomic_path

log = logging.getLogger(__name__)

ENV_OFF, ENV_DIR, ENV_LIMIT = "DTDATA_MODEL_CACHE", "DTDATA_CACHE_DIR", "DTDATA_MODEL_CACHE_MB"
DEFAULT_LIMIT_MB = 2048
_SUFFIX = ".mjb"
_FORMAT = "dtdata-mjb-1"  # in every key: files of another layout are never read (they age out of the cache)
_STALE_TEMP_S = 3600.0  # a partial file or private link this old was left by a killed process
_FILE_ATTR = re.compile(r'\bfile="([^"]*)"')
_OFF = {"0", "off", "false", "no"}


@dataclass
class Stats:
    """What this process's compiles did: loaded from the cache, compiled (and written), compiled without it."""

    hits: int = 0
    writes: int = 0
    uncached: int = 0


stats = Stats()
_asset_digests: dict[tuple[str, int, int], bytes] = {}  # (path, size, mtime_ns) -> sha256 of its bytes


def enabled() -> bool:
    return os.environ.get(ENV_OFF, "1").strip().lower() not in _OFF


def cache_dir() -> Path:
    if root := os.environ.get(ENV_DIR):
        return Path(root) / "mjb"
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "dtdata" / "mjb"


def limit_bytes() -> int:
    raw = os.environ.get(ENV_LIMIT)
    try:
        mb = float(raw) if raw else DEFAULT_LIMIT_MB
    except ValueError:
        mb = DEFAULT_LIMIT_MB
    return max(0, int(mb * 2**20))


def model_key(xml: str) -> str | None:
    """The cache key of `xml`: sha256 over MuJoCo's version, the XML and each loaded file's bytes; None when an
    asset is named by a relative path (resolved against a folder the XML does not fix) or cannot be read."""
    import mujoco

    h = hashlib.sha256()
    h.update(f"{_FORMAT} mujoco {mujoco.__version__} {mujoco.mj_versionString()}\0".encode())
    h.update(xml.encode())
    for name in sorted(set(_FILE_ATTR.findall(xml))):
        if not os.path.isabs(name):
            return None
        digest = _asset_digest(name)
        if digest is None:
            return None
        h.update(b"\0" + name.encode() + b"\0" + digest)
    return h.hexdigest()


def _asset_digest(path: str) -> bytes | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    memo = (path, st.st_size, st.st_mtime_ns)
    if (digest := _asset_digests.get(memo)) is None:
        h = hashlib.sha256()
        try:
            with open(path, "rb") as f:
                while chunk := f.read(1 << 20):
                    h.update(chunk)
        except OSError:
            return None
        digest = _asset_digests[memo] = h.digest()
    return digest


def compile_model(xml: str) -> Any:
    """mujoco.MjModel.from_xml_string(xml), through the cache when it is on; raises what MuJoCo raises."""
    import mujoco

    key = model_key(xml) if enabled() else None
    if key is None:
        stats.uncached += 1
        return mujoco.MjModel.from_xml_string(xml)
    folder = cache_dir()
    path = folder / f"{key}{_SUFFIX}"
    model = _load(path)
    if model is not None:
        stats.hits += 1
        with contextlib.suppress(OSError):
            os.utime(path)  # recently used: kept longest when the cache is trimmed
        return model
    model = mujoco.MjModel.from_xml_string(xml)
    if _write(model, folder, path):
        stats.writes += 1
    else:
        stats.uncached += 1
    return model


def _load(path: Path) -> Any:
    """The model in cache file `path`, or None when there is none or it does not load (then it is removed).

    MuJoCo reads it through a hard link of this process's own, so that a file another process removes (a trim)
    or replaces meanwhile is read whole or not at all."""
    import mujoco

    private = path.with_name(f".{path.stem[:16]}.{os.getpid()}.{uuid.uuid4().hex[:8]}.load")
    try:
        os.link(path, private)
    except FileNotFoundError:
        return None
    except OSError:  # a file system without hard links: read it in place
        private = path
        if not path.is_file():
            return None
    said: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(said.append)  # MuJoCo's own would print and write MUJOCO_LOG.TXT in the cwd
    try:
        return mujoco.MjModel.from_binary_path(str(private))
    except Exception as exc:  # torn by a disk error, or not MuJoCo's: compile it again and replace it
        why = "; ".join([*(w.strip() for w in said), str(exc)])
        log.warning("compiled-model cache: %s does not load (%s); compiling the model again", path, why)
        with contextlib.suppress(OSError):
            path.unlink()
        return None
    finally:
        mujoco.set_mju_user_warning(previous)
        if private != path:
            with contextlib.suppress(OSError):
                os.unlink(private)


def guard_xml(sim: Any, xml: str) -> None:
    """Give robosuite simulation `sim` on a model of `xml` a get_xml() that returns its own model's text, as
    robosuite's does right after compiling it: mj_saveLastXML writes the last compiled model (whatever model
    it is handed), which may be another (a model from the cache, a compile since), so `xml` is compiled
    again, given the live model's current values, and saved."""
    wrapper = weakref.ref(sim.model)  # not the model itself: no reference cycle, freed as soon as it is dropped

    def get_xml() -> str:
        return saved_xml(xml, wrapper()._model)

    sim.model.get_xml = get_xml


def saved_xml(xml: str, model: Any) -> str:
    """What mj_saveLastXML writes for `model` (compiled from `xml`, its values changed since): the text of `xml`
    compiled again with `model`'s arrays and options copied in."""
    import mujoco

    fresh = mujoco.MjModel.from_xml_string(xml)
    for name in dir(model):
        value = getattr(model, name, None)
        if not name.startswith("_") and hasattr(value, "shape") and hasattr(value, "dtype"):
            getattr(fresh, name)[...] = value
    for name in dir(model.opt):
        value = getattr(model.opt, name)
        if not name.startswith("_") and not callable(value):
            setattr(fresh.opt, name, value)
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "model.xml")
        mujoco.mj_saveLastXML(path, fresh)
        with open(path) as f:
            return f.read()


def _write(model: Any, folder: Path, path: Path) -> bool:
    import mujoco

    limit = limit_bytes()
    if limit == 0:
        return False
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as partial:  # dtdata's one staged-write scheme
            mujoco.mj_saveModel(model, str(partial), None)
    except OSError as exc:
        log.debug("compiled-model cache: cannot write %s (%s)", path, exc)
        return False
    trim(folder, limit, keep=path)
    return True


def trim(folder: Path, limit: int, keep: Path | None = None) -> None:
    """Remove the least recently used models until the folder holds at most `limit` bytes (never `keep`), and
    the temporary files and links of processes that were killed."""
    entries, now = [], time.time()
    with contextlib.suppress(OSError):
        for entry in os.scandir(folder):
            try:
                st = entry.stat()
            except OSError:
                continue
            if entry.name.endswith((".partial", ".load")):
                if now - st.st_mtime > _STALE_TEMP_S:
                    with contextlib.suppress(OSError):
                        os.unlink(entry.path)
            elif entry.name.endswith(_SUFFIX):
                entries.append((st.st_mtime, st.st_size, entry.path))
    total = sum(size for _, size, _ in entries)
    for _, size, name in sorted(entries):
        if total <= limit:
            break
        if keep is not None and name == str(keep):
            continue
        with contextlib.suppress(OSError):
            os.unlink(name)
            total -= size


@contextlib.contextmanager
def robosuite_compiles() -> Iterator[None]:
    """Within it, robosuite's own model compiles go through the cache, each simulation with `guard_xml`."""
    try:
        from robosuite.utils.binding_utils import MjSim
    except ImportError:
        yield
        return
    original = MjSim.__dict__.get("from_xml_string")
    if original is None:
        yield
        return

    def from_xml_string(cls: Any, xml: str) -> Any:
        sim = cls(compile_model(xml))
        guard_xml(sim, xml)  # loaded or compiled: another compile may come before anyone asks for its XML
        return sim

    MjSim.from_xml_string = classmethod(from_xml_string)
    try:
        yield
    finally:
        MjSim.from_xml_string = original
