"""A motion library: folders of BVH files, analysed, grouped by skeleton family.

Each file is loaded with :func:`appliance.motion.load_bvh`, turned Y up, resampled to the database
frame rate and analysed (:mod:`offline_tools.motion_analysis`, cached on disk). A file that cannot
be read or analysed, whatever the exception, is reported with its error (file, what, where) and the
rest goes on. Folders are searched through symbolic links (a library is often assembled from links
to other folders), each real folder once, so a link loop ends. Files of different skeletons cannot share
one database (the box plays one skeleton), so the clips are grouped by
:func:`appliance.motion.skeleton_family` and a build picks one family.
"""

from __future__ import annotations

import os
import traceback
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

from appliance.errors import AnalysisError, BvhError, DanceboxError

from .motion_analysis import AnalysedClip, MotionSettings, analyse_file, cached_analysis

Progress = Callable[[int, int, str], None]  # (files done, files in all, name of the last one)


class FileError(NamedTuple):
    """A file the library could not use.

    Attributes
    ----------
    path : str
        The file (or folder that could not be searched).
    error : str
        What went wrong, as the user reads it.
    where : str
        ``file:line`` of a malformed BVH; for an unexpected exception the line of code that raised
        it (a bug to report); the path otherwise.
    """

    path: str
    error: str
    where: str

    def as_dict(self) -> dict[str, str]:
        return {"path": self.path, "error": self.error, "where": self.where}


def file_error(path: str, exc: BaseException) -> FileError:
    """The :class:`FileError` of ``exc`` raised while reading or analysing ``path``."""
    if isinstance(exc, BvhError):
        return FileError(path, str(exc), f"{exc.path or path}:{exc.line}" if exc.line else path)
    if isinstance(exc, DanceboxError):
        return FileError(path, str(exc), path)
    frames = traceback.extract_tb(exc.__traceback__)
    where = f"{frames[-1].filename}:{frames[-1].lineno} in {frames[-1].name}" if frames else path
    return FileError(path, f"{path}: unexpected {type(exc).__name__}: {exc} (a bug in dancebox; the "
                           "rest of the library goes on without this file)", where)


@dataclass
class Library:
    """Every readable clip of a library and what went wrong with the others.

    Attributes
    ----------
    clips : list[AnalysedClip]
        In path order.
    errors : list[FileError]
        One per file that could not be used.
    folders : list[str]
        Where the library was searched, for messages.
    """

    clips: list[AnalysedClip] = field(default_factory=list)
    errors: list[FileError] = field(default_factory=list)
    folders: list[str] = field(default_factory=list)

    @property
    def families(self) -> dict[str, list[AnalysedClip]]:
        """Clips by skeleton family, largest family (in seconds) first."""
        groups: dict[str, list[AnalysedClip]] = {}
        for clip in self.clips:
            groups.setdefault(clip.family, []).append(clip)
        return dict(sorted(groups.items(), key=lambda kv: -sum(c.motion.duration for c in kv[1])))

    @property
    def seconds(self) -> float:
        return sum(c.motion.duration for c in self.clips)

    def describe_families(self) -> str:
        """One line per family: name, files, minutes; for error messages."""
        return "; ".join(f"{name} ({len(clips)} files, {sum(c.motion.duration for c in clips) / 60:.1f} min)"
                         for name, clips in self.families.items())


def find_bvh_files(folders: Iterable[str | os.PathLike], errors: list[FileError] | None = None) -> list[Path]:
    """Every ``.bvh`` (any letter case) under the folders, recursively; a file may be named directly.

    Symbolic links to folders are followed (``Path.rglob`` does not follow them on Python 3.11),
    each real folder searched once, so links that loop back end there. A folder that cannot be
    listed is added to ``errors`` when given, and the search goes on.

    Raises
    ------
    AnalysisError
        A folder does not exist.
    """
    found: list[Path] = []
    seen: set[str] = set()  # real paths of the folders searched
    for folder in folders:
        folder = Path(folder)
        if folder.is_file():
            found.append(folder)
        elif folder.is_dir():
            found.extend(_walk(folder, seen, errors))
        else:
            raise AnalysisError(f"{folder}: no such motion library folder")
    return sorted(dict.fromkeys(p.resolve() for p in found))


def _walk(folder: Path, seen: set[str], errors: list[FileError] | None) -> list[Path]:
    def unreadable(exc: OSError) -> None:
        if errors is not None:
            errors.append(FileError(str(exc.filename or folder), f"{exc.filename or folder}: cannot list the "
                                    f"folder: {exc.strerror or exc}", str(exc.filename or folder)))

    found = []
    for here, subfolders, names in os.walk(folder, followlinks=True, onerror=unreadable):
        real = os.path.realpath(here)
        if real in seen:  # reached again through a link: a loop, or a folder linked twice
            subfolders[:] = []
            continue
        seen.add(real)
        subfolders.sort()
        for name in names:
            path = Path(here) / name
            if path.suffix.lower() != ".bvh":
                continue
            if path.is_file():
                found.append(path)
            elif path.is_symlink() and errors is not None:
                errors.append(FileError(str(path), f"{path}: a link to nothing ({os.readlink(path)})", str(path)))
    return found


def _analyse_one(job: tuple[str, MotionSettings, bool]) -> tuple[str, AnalysedClip | None, FileError | None]:
    path, settings, use_cache = job
    try:
        return path, analyse_file(path, settings, use_cache=use_cache), None
    except Exception as exc:  # noqa: BLE001 - one bad file, whatever breaks, never stops the scan
        return path, None, file_error(path, exc)


def load_library(folders: Sequence[str | os.PathLike], settings: MotionSettings = MotionSettings(), *,
                 jobs: int = 1, use_cache: bool = True, progress: Progress | None = None) -> Library:
    """Load and analyse every BVH file under ``folders``.

    Parameters
    ----------
    folders : sequence of str or PathLike
        Library folders (searched recursively) or single files.
    settings : MotionSettings
        Analysis rate and keyframe choices.
    jobs : int
        Worker processes (1: in this process).
    use_cache : bool
        Read and write the per-file analysis cache.
    progress : callable, optional
        Called as ``progress(done, total, name)`` after each file.

    Returns
    -------
    Library
        Unreadable files are listed in ``errors``; the library may be empty.

    Raises
    ------
    AnalysisError
        A folder does not exist.
    """
    folders = list(folders)
    search_errors: list[FileError] = []
    paths = [str(p) for p in find_bvh_files(folders, search_errors)]
    work = [(p, settings, use_cache) for p in paths]
    results: dict[str, tuple[AnalysedClip | None, FileError | None]] = {}

    def record(item: tuple[str, AnalysedClip | None, FileError | None]) -> None:
        results[item[0]] = item[1:]
        if progress is not None:
            progress(len(results), len(paths), Path(item[0]).name)

    if jobs > 1 and use_cache:  # cached files are read here: worker processes cost more to start than that
        misses = []
        for job in work:
            clip = cached_analysis(job[0], settings)
            if clip is None:
                misses.append(job)
            else:
                record((job[0], clip, None))
        work = misses
    if jobs > 1 and len(work) > 1:
        from concurrent.futures import ProcessPoolExecutor
        import multiprocessing

        context = multiprocessing.get_context("fork" if os.name == "posix" else "spawn")
        with ProcessPoolExecutor(max_workers=min(jobs, len(work)), mp_context=context) as pool:
            futures = {pool.submit(_analyse_one, job): job[0] for job in work}
            for future, path in futures.items():
                try:
                    record(future.result())
                except Exception as exc:  # noqa: BLE001 - a worker that died (killed, out of memory)
                    record((path, None, file_error(path, exc)))
    else:
        for job in work:
            record(_analyse_one(job))
    library = Library(errors=search_errors, folders=[str(f) for f in folders])
    for path in paths:
        clip, error = results[path]
        if clip is not None:
            library.clips.append(clip)
        else:
            library.errors.append(error or FileError(path, f"{path}: unknown error", path))
    return library


def select_family(library: Library, family: str | None = None) -> tuple[str, list[AnalysedClip]]:
    """The clips of one skeleton family.

    Parameters
    ----------
    library : Library
    family : str, optional
        A family name or an unambiguous prefix of one (``"daz"``); needed when the library mixes
        families.

    Raises
    ------
    AnalysisError
        The library is empty, mixes families and none was chosen, or the chosen one is not there;
        the message lists the families found.
    """
    families = library.families
    if not families:
        where = f" under {', '.join(library.folders)}" if library.folders else ""
        if library.errors:
            detail = f"; {len(library.errors)} file(s) failed, first: {library.errors[0].error}"
        else:
            detail = " (no file ending in .bvh there, in any subfolder or linked folder)"
        raise AnalysisError(f"the motion library is empty: no readable BVH file{where}{detail}")
    if family is None:
        if len(families) == 1:
            return next(iter(families.items()))
        raise AnalysisError(
            f"the motion library mixes {len(families)} skeleton families: {library.describe_families()}; "
            "one database plays one skeleton: choose one with --skeleton FAMILY (a prefix is enough)")
    matches = [name for name in families if name == family] or [n for n in families if n.startswith(family)]
    if len(matches) != 1:
        how = "matches none" if not matches else f"matches {len(matches)}"
        raise AnalysisError(f"--skeleton {family!r} {how} of the families found: {library.describe_families()}")
    return matches[0], families[matches[0]]
