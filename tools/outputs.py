"""Output files of ``hemosuction run``, written atomically.

Every file goes to a temporary name in its final folder (``.<name>.<pid>.<random>.tmp<suffix>``) and is moved into
place by ``os.replace`` only when complete, so a run that is killed or fails never leaves a partial file under the
final name (at worst a hidden ``.tmp`` file next to it). Missing parent folders are created.

- ``OutputPaths``: every output path of a command checked before any long work starts (a file where a file is
  meant, its folder creatable and writable), the folders it had to create removed again if they end up empty.
- ``write_json(path, data)``: a JSON summary (NaN and infinity are written as ``null``, never as bare tokens).
- ``write_csv(path, header, rows)``: a table (floats with 12 significant digits).
- ``write_image(path, image)``: an 8-bit RGB or grey image (OpenCV, its format from the suffix).
Every command writes its JSON and CSV files through these two.
- ``PointsWriter``: a USD stage with the active particles as a time-sampled ``UsdGeom.Points`` prim, one sample
  per simulation step (time code = step, ``timeCodesPerSecond`` = 1 / dt = 100), in cm (``metersPerUnit`` 0.01),
  Y up, with the tissue solid as a static ``UsdGeom.Mesh``.
"""

from __future__ import annotations

import contextlib
import csv
import errno
import io
import json
import math
import os
import re
import tempfile
from pathlib import Path

import numpy as np


USD_SUFFIXES = (".usda", ".usdc", ".usd")
"""Suffixes of the USD layers the project writes (the suffix picks the format)."""


class OutputError(ValueError):
    """An output path that cannot be written; the message names the flag and the path."""


KEEP = "it is not replaced: remove it first, or choose another name"
"""How a refusal to replace a file that is there ends."""
RRD_MAGIC = b"RRF"
"""How every rerun recording file begins."""
RRD_APPLICATION = b"hemosuction"
"""The application id of this project's recordings (``tools.viewer``), which rerun writes near a file's start."""


def _starts_with(path: Path, magic: bytes) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(len(magic)) == magic
    except OSError:
        return False


def json_object(path: Path) -> dict | None:
    """The JSON object in ``path``, or None (not readable, not JSON, not an object)."""
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _a_runs_json(data: dict | None) -> bool:
    """Whether ``data`` is the JSON of a ``hemosuction run`` (the versions it ran with, ours among them, and its
    curve; not another command's file, which names its ``format``), which the next run may replace."""
    return data is not None and isinstance(data.get("versions"), dict) and "hemosuction" in data["versions"] \
        and {"scene", "policy", "remaining"} <= set(data) and "format" not in data


def _our_recording(path: Path) -> bool:
    """Whether ``path`` is a rerun recording that this project wrote (its application id in the file's first
    block), which the next run may replace; another program's recording is kept."""
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return False
    return head.startswith(RRD_MAGIC) and RRD_APPLICATION in head


class OutputPaths:
    """The output paths of one command, checked up front.

    ``file(flag, path)`` and ``folder(flag, path)`` check a path (raising ``OutputError`` naming the flag, the
    path and the reason) and create the folders it needs; ``cleanup()`` removes each folder they created that is
    still empty (deepest first), so a command that fails or is interrupted leaves no empty folders behind. Use it
    as a context manager to clean up on the way out."""

    def __init__(self):
        self.created: list[Path] = []
        """Folders created by the checks, in creation order."""

    def __enter__(self) -> "OutputPaths":
        return self

    def __exit__(self, *exc) -> None:
        self.cleanup()

    def usd_file(self, flag: str, path: str | os.PathLike, *, replaces: tuple[str, ...]) -> Path:
        """``file``, for a USD layer this project writes: its suffix must pick a format USD writes layer by layer
        (``USD_SUFFIXES``; a ``.usdz`` package cannot be written so, and another suffix is no USD file), and a file
        already there must be one this project wrote of a kind in ``replaces`` (``stage_origin``: ``"run"``, a run's
        particles; ``"scene"``), unchanged since: a user's own stage, one of ours they edited, or one of the other kind
        (a recording a scene would replace, a scene a recording would) is kept."""
        checked = self.file(flag, path)  # a folder, a device: said first
        suffix = checked.suffix
        if suffix not in USD_SUFFIXES:
            why = " (.usdz is a package, which USD does not write layer by layer)" if suffix.lower() == ".usdz" else ""
            raise OutputError(f"{flag} {path}: the suffix picks the format: {', '.join(USD_SUFFIXES)}{why}")
        if checked.is_file():
            origin = stage_origin(checked)
            keep = KEEP
            if origin is None:
                raise OutputError(f"{flag} {path}: exists and is not a stage that hemosuction wrote (one of your "
                                  f"own?); {keep}")
            if origin == "edited":
                raise OutputError(f"{flag} {path}: hemosuction wrote this stage, but it has been edited since (its "
                                  f"content no longer matches what was written); {keep}")
            if origin not in replaces:
                raise OutputError(f"{flag} {path}: is {WRITTEN_AS[origin]}, not "
                                  f"{' or '.join('a ' + ORIGINS[o] for o in replaces)}; {keep}")
        return checked

    def csv_file(self, flag: str, path: str | os.PathLike, *, or_json: bool = False) -> Path:
        """``file``, for a table of numbers: named ``.csv`` (or, with ``or_json``, ``.json``; ``robot export --out
        cavity.usda`` wrote a CSV over a stage)."""
        checked = self.file(flag, path)
        suffixes = (".csv", ".json") if or_json else (".csv",)
        if checked.suffix.lower() not in suffixes:
            raise OutputError(f"{flag} {path}: the output is named {' or '.join(suffixes)} (its format)")
        return checked

    def rrd_file(self, flag: str, path: str | os.PathLike) -> Path:
        """``file``, for a rerun recording: named ``.rrd``, which is what rerun opens and how a reader tells it (a
        recording named ``x.txt`` or ``x.json`` is taken for something else, and the run's JSON may go next to it)."""
        checked = self.file(flag, path)  # a folder, a device: said first
        if checked.suffix != ".rrd":
            raise OutputError(f"{flag} {path}: a rerun recording is named .rrd")
        return checked

    def json_file(self, flag: str, path: str | os.PathLike) -> Path:
        """``file``, for a JSON summary: named ``.json`` (``--json runs.jsonl`` replaced a benchmark's journal).
        What ``file`` refuses (a folder, a device) is said first."""
        checked = self.file(flag, path)
        if checked.suffix != ".json":
            raise OutputError(f"{flag} {path}: a JSON summary is named .json")
        return checked

    @staticmethod
    def ours_to_replace(flag: str, path: str | os.PathLike) -> None:
        """``OutputError`` if a file at ``path`` (a run's ``.json`` or ``.rrd``) is not one that a run writes: a
        user's own notes named ``mine.json`` were replaced without a word. (After the checks that say more: the
        file is the scene itself, it lies in an experiment's folder.)"""
        path = Path(path)
        if not path.is_file():
            return
        if path.suffix == ".rrd" and not _our_recording(path):
            what = "a rerun recording of another program's" if _starts_with(path, RRD_MAGIC) else \
                "not a rerun recording (one of your own?)"
            raise OutputError(f"{flag} {path}: exists and is {what}; {KEEP}")
        data = json_object(path) if path.suffix == ".json" else None
        if path.suffix == ".json" and not _a_runs_json(data):
            kind = (data or {}).get("format")  # our other commands' files name theirs (hemosuction-render, …)
            what = f"another command's ({kind})" if isinstance(kind, str) and kind else "one of your own?"
            raise OutputError(f"{flag} {path}: exists and is not a run's JSON that hemosuction wrote ({what}); {KEEP}")

    def file(self, flag: str, path: str | os.PathLike) -> Path:
        """Check that ``path`` can be written as a file (atomically, through a temporary name in its folder)."""
        path = Path(path)
        try:
            if "\0" in str(path):
                raise OutputError(f"{flag} {str(path)!r}: a path cannot hold a NUL character")
            if not str(path) or path.name in ("", ".", ".."):
                raise OutputError(f"{flag} {str(path)!r}: names no file")
            if path.is_dir():
                raise OutputError(f"{flag} {path}: is a folder; name a file in it")
            if path.exists() and not path.is_file():
                raise OutputError(f"{flag} {path}: exists and is not a regular file (a device or a pipe)")
            if path.exists() and not os.access(path, os.W_OK):
                raise OutputError(f"{flag} {path}: exists and cannot be written (permission denied)")
            self._make_folder(flag, path, path.parent)
        except ValueError as exc:  # e.g. an embedded NUL byte
            raise exc if isinstance(exc, OutputError) else OutputError(f"{flag} {path!r}: {exc}") from None
        except OSError as exc:  # e.g. a name too long for the file system
            raise OutputError(f"{flag} {path}: {exc.strerror or exc}") from None
        return path

    @staticmethod
    def apart_from_inputs(flag: str, path: str | os.PathLike, inputs: dict) -> None:
        """``OutputError`` if output ``path`` is one of the command's input files (``inputs``: flag → path or None;
        the same file by any name, links followed): writing it would replace what the command reads."""
        out = Path(path)
        for name, given in inputs.items():
            if given is None or not Path(given).is_file():
                continue
            same = out.exists() and os.path.samefile(out, given) or out.resolve() == Path(given).resolve()
            if same:
                raise OutputError(f"{flag} {path}: is the file {name} reads ({given}); writing it would replace that "
                                  "input: name another file")

    def folder(self, flag: str, path: str | os.PathLike) -> Path:
        """Check that ``path`` is (or can be made) a folder that files can be written in; creates it."""
        path = Path(path)
        try:
            if "\0" in str(path):
                raise OutputError(f"{flag} {str(path)!r}: a path cannot hold a NUL character")
            if not str(path):
                raise OutputError(f"{flag} '': names no folder")
            if path.exists() and not path.is_dir():
                raise OutputError(f"{flag} {path}: is a file, not a folder")
            self._make_folder(flag, path, path)
        except ValueError as exc:
            raise exc if isinstance(exc, OutputError) else OutputError(f"{flag} {path!r}: {exc}") from None
        except OSError as exc:
            raise OutputError(f"{flag} {path}: {exc.strerror or exc}") from None
        return path

    def files_in(self, flag: str, folder: str | os.PathLike, names, folders=()) -> None:
        """Check, before any run, the files (``names``) and sub-folders (``folders``) a command writes in the folder
        ``folder`` (made by ``folder``): a folder where a file goes (``table.json/``), a file where a folder goes,
        a file that cannot be written. Each is named with ``flag``."""
        folder = Path(folder)
        for name in names:
            target = folder / name
            if target.is_dir():
                raise OutputError(f"{flag} {folder}: {target} is a folder, where the command writes its file {name}")
            self.file(flag, target)
        for name in folders:
            target = folder / name
            if target.exists() and not target.is_dir():
                raise OutputError(f"{flag} {folder}: {target} is a file, where the command writes its folder {name}")

    def _make_folder(self, flag: str, path: Path, folder: Path) -> None:
        missing = []
        probe = folder
        while not probe.exists():
            if probe.is_symlink():
                raise OutputError(f"{flag} {path}: {probe} is a broken link")
            missing.append(probe)
            if probe.parent == probe:
                break
            probe = probe.parent
        if probe.exists() and not probe.is_dir():
            raise OutputError(f"{flag} {path}: {probe} is a file, not a folder")
        for new in reversed(missing):
            try:
                new.mkdir()
            except FileExistsError:
                if not new.is_dir():
                    raise OutputError(f"{flag} {path}: {new} is a file, not a folder") from None
            except OSError as exc:
                raise OutputError(f"{flag} {path}: cannot create the folder {new}: {_why(exc, new.parent)}") from None
            else:
                self.created.append(new)
        try:  # writable, for whoever runs this (root too): create and remove a file there
            times = os.stat(folder)
            fd, name = tempfile.mkstemp(dir=folder, prefix=".hemosuction-probe.")
            os.close(fd)
            os.unlink(name)
        except OSError as exc:
            raise OutputError(f"{flag} {path}: cannot write in {folder}: {_why(exc, folder)}") from None
        with contextlib.suppress(OSError):  # the probe leaves the folder as it found it (a refused one too)
            os.utime(folder, ns=(times.st_atime_ns, times.st_mtime_ns))

    def cleanup(self) -> None:
        """Remove the folders the checks created that are still empty."""
        for folder in reversed(self.created):
            with contextlib.suppress(OSError):
                folder.rmdir()
        self.created = [f for f in self.created if f.exists()]


def _why(exc: OSError, folder: Path) -> str:
    """What an OSError says, but for the "No such file or directory" that /proc and /sys answer for a new file or
    folder in a folder that is there."""
    if exc.errno == errno.ENOENT and folder.is_dir():
        return f"{folder} takes no new files or folders (a virtual file system such as /proc or /sys?)"
    return exc.strerror or str(exc)


STALE_AFTER = 60.0
"""Seconds since a leftover temporary file was last written before ``temporary_path`` may remove it."""


def _alive(pid: int) -> bool:
    """Whether a process ``pid`` runs on this machine (one we may not signal counts as running)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return True
    return True


LEFTOVER = re.compile(r"^\.[^/]+\.(\d+)\.[A-Za-z0-9_]+\.tmp(\.[A-Za-z0-9]+)?$")
"""The name ``temporary_path`` gives a temporary file: ``.<name>.<pid>.<random>.tmp<suffix>``."""


def remove_leftovers(path: str | os.PathLike) -> list[Path]:
    """Remove the temporary files in ``path``'s folder (``temporary_path``'s names, of any final file) that a
    process killed while writing left behind (``kill -9``, a power cut: no handler runs): those of a process no
    longer running here, untouched for :data:`STALE_AFTER` s (a file written from another machine of a cluster, into
    a shared folder, keeps changing). Returns what was removed."""
    import time

    final, removed = Path(path), []
    try:
        found = [(n, m.group(1)) for n in os.listdir(final.parent) if (m := LEFTOVER.match(n))]
    except OSError:
        return removed
    for name, pid in found:
        leftover = final.parent / name
        try:
            if _alive(int(pid)) or time.time() - leftover.stat().st_mtime < STALE_AFTER:
                continue
            leftover.unlink()
        except OSError:
            continue
        removed.append(leftover)
    return removed


_SWEPT: set[str] = set()
"""The folders ``temporary_path`` has cleared of leftovers in this process (once each: a render writes hundreds of
frames into one folder, and listing it for each would grow with its square)."""


def temporary_path(path: str | os.PathLike) -> Path:
    """A fresh temporary file in ``path``'s folder (created, with the parents), keeping ``path``'s suffix so that
    format-by-suffix writers (USD) pick the right format. The caller moves it into place or removes it. The
    leftovers of a writer killed before it could remove its own go first, once a folder in a process
    (``remove_leftovers``)."""
    final = Path(path)
    final.parent.mkdir(parents=True, exist_ok=True)
    folder = os.path.abspath(final.parent)
    if folder not in _SWEPT:
        remove_leftovers(final)
        _SWEPT.add(folder)
    fd, name = tempfile.mkstemp(dir=final.parent, prefix=f".{final.name}.{os.getpid()}.", suffix=f".tmp{final.suffix}")
    os.close(fd)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(name, 0o666 & ~umask)  # mkstemp makes it private; the final file gets the usual permissions
    return Path(name)


WRITTEN_BY_US = ("hemosuction scene '", "hemosuction procedural cavity '", "hemosuction run:")
"""How the documentation (scenes) or the comment (a run's particles) of every stage this project writes begins."""
ORIGINS = {"run": "run's particles (run --usd)", "scene": "scene"}
"""The kinds of stage this project writes, as ``stage_origin`` tells them, and how a message names them."""
WRITTEN_AS = {"run": "a run's particles that hemosuction wrote (run --usd)",
              "scene": "a scene that hemosuction wrote (scene author or generate)"}
"""How a refusal names a stage of each kind that is there."""


def stage_origin(path: str | os.PathLike) -> str | None:
    """What the file at ``path`` is: ``"run"`` (a run's particles), ``"scene"`` (a scene that ``scene author`` or
    ``scene generate`` wrote, unchanged since: ``scenes.author.edited_since_written``), ``"edited"`` (such a scene,
    changed since), or ``None`` (no USD layer that this project wrote)."""
    try:
        from pxr import Sdf

        layer = Sdf.Layer.OpenAsAnonymous(str(path))
    except Exception:  # not a USD file at all
        return None
    if layer is None:
        return None
    if str(layer.comment).startswith(WRITTEN_BY_US[2]):
        return "run"
    if not str(layer.documentation).startswith(WRITTEN_BY_US[:2]):
        return None
    from hemosuction.scenes.author import edited_since_written

    return "edited" if edited_since_written(path) else "scene"


def written_by_hemosuction(path: str | os.PathLike) -> bool:
    """Whether the file at ``path`` is a USD layer that this project wrote and nobody has changed since."""
    return stage_origin(path) in ORIGINS


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike):
    """``with atomic_path(final) as tmp:`` write ``tmp``; on a clean exit it replaces ``final``, on an exception
    it is removed and ``final`` is left as it was."""
    tmp = temporary_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def write_image(path: str | os.PathLike, image) -> Path:
    """Write an 8-bit image atomically, its format from the suffix (OpenCV): (rows, columns, 3) RGB (stored as the
    file format's BGR) or (rows, columns) grey."""
    import cv2

    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[2] != 3):
        raise ValueError(f"write_image {path}: expected a uint8 (rows, columns[, 3]) image, got {image.dtype} "
                         f"{image.shape}")
    ok, data = cv2.imencode(Path(path).suffix or ".png", image[..., ::-1] if image.ndim == 3 else image)
    if not ok:
        raise OSError(f"{path}: OpenCV could not encode the image")
    with atomic_path(path) as tmp:
        tmp.write_bytes(data.tobytes())
    return Path(path)


def jsonable(value):
    """``value`` with numpy scalars and arrays turned into Python ones and non-finite floats into ``None``."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        f = float(value)
        return f if math.isfinite(f) else None
    if isinstance(value, Path):
        return str(value)
    return value


def _cell(value):
    if isinstance(value, (float, np.floating)):
        return f"{float(value):.12g}"  # 12 significant digits: below a nanometre for set-points in metres
    return value


def write_csv(path: str | os.PathLike, header: list[str], rows) -> Path:
    """Write a CSV with a header row, atomically; floats with 12 significant digits, other cells as they are."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    for row in rows:
        writer.writerow([_cell(v) for v in row])
    with atomic_path(path) as tmp:
        tmp.write_text(buffer.getvalue(), encoding="utf-8")
    return Path(path)


def write_json(path: str | os.PathLike, data: dict) -> Path:
    """Write ``data`` as indented JSON to ``path``, atomically; returns the path."""
    text = json.dumps(jsonable(data), indent=2, allow_nan=False) + "\n"
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


class PointsWriter:
    """Collects the active particles of every step into an in-memory USD stage and writes it on ``close``.

    ``prims`` are the names of the ``UsdGeom.Points`` prims under ``/World`` (one per episode variant); each sample
    is written with ``add(prim, step, points)``: positions [cm], shape (n, 3), n may change from step to step."""

    def __init__(self, path: str | os.PathLike, *, prims=("Blood",), dt: float = 0.01, particle_radius: float = 0.3,
                 tissue_vertices=None, tissue_triangles=None):
        from pxr import Gf, Tf, Usd, UsdGeom, Vt

        self.path = Path(path)
        self._Vt, self._Gf = Vt, Gf
        self.stage = Usd.Stage.CreateInMemory()
        self.stage.SetMetadata("comment", "hemosuction run: active blood particles, one time sample per step")
        UsdGeom.SetStageUpAxis(self.stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(self.stage, 0.01)
        self.stage.SetTimeCodesPerSecond(1.0 / dt)
        world = UsdGeom.Xform.Define(self.stage, "/World")
        self.stage.SetDefaultPrim(world.GetPrim())
        if tissue_vertices is not None and tissue_triangles is not None:
            mesh = UsdGeom.Mesh.Define(self.stage, "/World/Tissue")
            tris = np.asarray(tissue_triangles, dtype=np.int32).reshape(-1, 3)
            mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(np.asarray(tissue_vertices, dtype=np.float32)))
            mesh.CreateFaceVertexCountsAttr(Vt.IntArray.FromNumpy(np.full(len(tris), 3, dtype=np.int32)))
            mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(tris.ravel()))
            mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
            mesh.CreateDisplayColorAttr([Gf.Vec3f(0.85, 0.6, 0.55)])
        self._points = {}
        for name in prims:
            pts = UsdGeom.Points.Define(self.stage, f"/World/{Tf.MakeValidIdentifier(str(name))}")
            pts.CreateDisplayColorAttr([Gf.Vec3f(0.6, 0.02, 0.02)])
            self._points[name] = (pts.CreatePointsAttr(), pts.CreateWidthsAttr(), pts)
        self._width = 2.0 * float(particle_radius)
        self._first: int | None = None
        self._last: int | None = None

    @property
    def prims(self) -> list[str]:
        """Names of the Points prims, in order."""
        return list(self._points)

    def add(self, prim: str, step: int, points) -> None:
        """One time sample (time code ``step``) of prim ``prim``: positions [cm], shape (n, 3)."""
        attr, widths, _ = self._points[prim]
        p = np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 3))
        attr.Set(self._Vt.Vec3fArray.FromNumpy(p), float(step))
        widths.Set(self._Vt.FloatArray.FromNumpy(np.full(len(p), self._width, dtype=np.float32)), float(step))
        self._first = step if self._first is None else min(self._first, step)
        self._last = step if self._last is None else max(self._last, step)

    def close(self) -> Path:
        """Write the stage (atomically) and return its path."""
        if self._first is not None:
            self.stage.SetStartTimeCode(float(self._first))
            self.stage.SetEndTimeCode(float(self._last))
        with atomic_path(self.path) as tmp:
            if not self.stage.GetRootLayer().Export(str(tmp)):
                raise OSError(f"could not write the USD stage {self.path}")
        return self.path


__all__ = ["ORIGINS", "USD_SUFFIXES", "WRITTEN_BY_US", "OutputError", "OutputPaths", "PointsWriter", "atomic_path",
           "jsonable", "stage_origin", "temporary_path", "write_csv", "write_json", "written_by_hemosuction"]
