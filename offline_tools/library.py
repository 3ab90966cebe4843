"""A motion library: folders of BVH files, analysed, grouped by skeleton family.

Each file is loaded with :func:`appliance.motion.load_bvh`, turned Y up, resampled to the database
frame rate and analysed (:mod:`offline_tools.motion_analysis`, cached on disk). A file that cannot
be read is reported with its error and the rest goes on. Files of different skeletons cannot share
one database (the box plays one skeleton), so the clips are grouped by
:func:`appliance.motion.skeleton_family` and a build picks one family.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from appliance.errors import AnalysisError, DanceboxError

from .motion_analysis import AnalysedClip, MotionSettings, analyse_file

Progress = Callable[[int, int, str], None]  # (files done, files in all, name of the last one)


@dataclass
class Library:
    """Every readable clip of a library and what went wrong with the others.

    Attributes
    ----------
    clips : list[AnalysedClip]
        In path order.
    errors : list[tuple[str, str]]
        ``(path, message)`` per file that could not be used.
    """

    clips: list[AnalysedClip] = field(default_factory=list)
    errors: list[tuple[str, str]] = field(default_factory=list)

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


def find_bvh_files(folders: Iterable[str | os.PathLike]) -> list[Path]:
    """Every ``.bvh`` (any letter case) under the folders, recursively; a file may be named directly.

    Raises
    ------
    AnalysisError
        A folder does not exist.
    """
    found: list[Path] = []
    for folder in folders:
        folder = Path(folder)
        if folder.is_file():
            found.append(folder)
        elif folder.is_dir():
            found.extend(p for p in folder.rglob("*") if p.suffix.lower() == ".bvh" and p.is_file())
        else:
            raise AnalysisError(f"{folder}: no such motion library folder")
    return sorted(dict.fromkeys(p.resolve() for p in found))


def _analyse_one(job: tuple[str, MotionSettings, bool]) -> tuple[str, AnalysedClip | None, str | None]:
    path, settings, use_cache = job
    try:
        return path, analyse_file(path, settings, use_cache=use_cache), None
    except DanceboxError as exc:
        return path, None, str(exc)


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
    paths = [str(p) for p in find_bvh_files(folders)]
    work = [(p, settings, use_cache) for p in paths]
    results: dict[str, tuple[AnalysedClip | None, str | None]] = {}

    def record(item: tuple[str, AnalysedClip | None, str | None]) -> None:
        results[item[0]] = item[1:]
        if progress is not None:
            progress(len(results), len(paths), Path(item[0]).name)

    if jobs > 1 and len(work) > 1:
        from concurrent.futures import ProcessPoolExecutor
        import multiprocessing

        context = multiprocessing.get_context("fork" if os.name == "posix" else "spawn")
        with ProcessPoolExecutor(max_workers=min(jobs, len(work)), mp_context=context) as pool:
            for item in pool.map(_analyse_one, work, chunksize=1):
                record(item)
    else:
        for job in work:
            record(_analyse_one(job))
    library = Library()
    for path in paths:
        clip, error = results[path]
        if clip is not None:
            library.clips.append(clip)
        else:
            library.errors.append((path, error or "unknown error"))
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
        detail = ""
        if library.errors:
            detail = f"; {len(library.errors)} file(s) failed, first: {library.errors[0][1]}"
        raise AnalysisError(f"the motion library is empty: no readable BVH file{detail}")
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
