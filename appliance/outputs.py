"""Optional outputs a gallery installation uses: the live dance recorded to BVH, poses over OSC.

- :class:`BvhRecorder` keeps the last frames in a fixed buffer and writes one BVH file per
  ``bvh_seconds`` into a folder, in a background thread, keeping at most ``bvh_keep`` files (the
  oldest are removed), so weeks of running never fill the disk or grow memory.
- :class:`OscSender` sends each pose over OSC/UDP (python-osc) to another renderer
  (TouchDesigner, Max, Unity) at a fixed rate. Messages, with prefix ``/dancebox``:

  ``/dancebox/frame``      t (song seconds), user intensity, motion intensity, segment
  ``/dancebox/positions``  J*3 floats: world joint positions, Y up, joint by joint
  ``/dancebox/rotations``  J*4 floats: local joint rotations (w, x, y, z)
  ``/dancebox/joints``     the joint names, sent once a second so a late listener learns them

  all in one bundle per frame, so a listener sees them together.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import queue
import threading
import time
from datetime import datetime
from typing import Any

import numpy as np

from .errors import DanceboxError

log = logging.getLogger(__name__)


class BvhRecorder:
    """Records poses of one skeleton to rolling BVH files.

    Parameters
    ----------
    folder : str
        Where files go (created if missing).
    skeleton : Motion
        The database's skeleton (``db.skeleton()``): names, offsets, End Sites.
    fps : float
        Frame rate the poses are added at (the daemon's loop rate).
    seconds : float
        Length of one file.
    keep : int
        Most files kept in `folder` (only files this recorder's naming matches are removed).
    """

    PREFIX = "dance-"

    def __init__(self, folder: str, skeleton, fps: float, *, seconds: float = 60.0, keep: int = 60):
        self.folder = folder
        self.skeleton = skeleton
        self.fps = float(fps)
        self.keep = int(keep)
        joints = len(skeleton.joint_names)
        self.capacity = max(1, int(round(seconds * fps)))
        self._rotations = np.zeros((self.capacity, joints, 4), dtype=np.float32)
        self._root = np.zeros((self.capacity, 3), dtype=np.float32)
        self._count = 0
        self.files_written = 0
        self.dropped_files = 0
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as exc:
            raise DanceboxError(f"cannot create the BVH recording folder {folder}: {exc.strerror}") from None
        # At most one file waiting: if the disk is that slow, a file is dropped (and counted).
        self._jobs: queue.Queue = queue.Queue(maxsize=1)
        self._thread = threading.Thread(target=self._write_loop, name="bvh-writer", daemon=True)
        self._thread.start()

    def add(self, rotations: np.ndarray, root: np.ndarray) -> None:
        """Add one pose: rotations ``(J, 4)`` local quaternions, root ``(3,)`` world position."""
        self._rotations[self._count] = rotations
        self._root[self._count] = root
        self._count += 1
        if self._count == self.capacity:
            self.flush()

    def flush(self, timeout: float = 0.0) -> None:
        """Hand the frames gathered so far to the writer thread (no-op when empty).

        The main loop never waits (`timeout` 0): when the writer is still busy with the previous
        file, this one is dropped and counted in `dropped_files`.
        """
        if self._count == 0:
            return
        job = (self._rotations[:self._count].copy(), self._root[:self._count].copy())
        self._count = 0
        try:
            self._jobs.put(job, timeout=timeout) if timeout > 0 else self._jobs.put_nowait(job)
        except queue.Full:
            self.dropped_files += 1
            log.warning("BVH recording: the writer is behind; %d frames not recorded", len(job[0]))

    def _write_loop(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            try:
                self._write(*job)
            except Exception as exc:  # a full disk must not stop the dance
                log.warning("BVH recording to %s failed: %s", self.folder, exc)
            finally:
                self._jobs.task_done()

    def _write(self, rotations: np.ndarray, root: np.ndarray) -> None:
        from .motion.bvh import save_bvh

        motion = dataclasses.replace(self.skeleton, rotations=rotations.astype(np.float64),
                                     root_translation=root.astype(np.float64), translations=None,
                                     frame_time=1.0 / self.fps)
        stamp = datetime.now().strftime("%Y%m%d-%H%M%S-%f")
        path = os.path.join(self.folder, f"{self.PREFIX}{stamp}.bvh")
        save_bvh(motion, path)
        self.files_written += 1
        self._prune()

    def _prune(self) -> None:
        files = sorted(f for f in os.listdir(self.folder) if f.startswith(self.PREFIX) and f.endswith(".bvh"))
        for name in files[:-self.keep]:
            try:
                os.unlink(os.path.join(self.folder, name))
            except OSError:
                pass

    def wait(self) -> None:
        """Block until every file handed over is written."""
        self._jobs.join()

    def close(self, timeout: float = 10.0) -> None:
        """Write what is left and wait for the writer."""
        self.flush(timeout)
        deadline = time.monotonic() + timeout
        while self._thread.is_alive() and time.monotonic() < deadline:
            try:
                self._jobs.put(None, timeout=0.1)
                break
            except queue.Full:
                continue
        self._thread.join(max(deadline - time.monotonic(), 0.0))


class OscSender:
    """Sends poses over OSC/UDP at most `rate` times per second, in one of the presets of
    :mod:`appliance.osc_formats` (`fmt`; ``"dancebox"`` is the layout described above).

    Parameters
    ----------
    host, port : str, int
    rate : float
        Most frames per second sent.
    prefix : str
        Address prefix of the ``dancebox`` and ``flat`` presets.
    joint_names : list of str, optional
        Needed by every preset but ``flat``; ``skeleton`` gives them too.
    fmt : str
        One of :data:`appliance.osc_formats.FORMATS`.
    skeleton : Motion, optional
        The database's rest skeleton (``db.skeleton()``): parents and offsets, for ``vmc`` and
        the humanoid names of ``osceleton`` and ``kinectv2``.
    figure_height : float, optional
        The figure's height in database units (scales the Kinect and VMC presets to metres).

    Raises
    ------
    DanceboxError
        python-osc is not installed, the host cannot be resolved, or the preset needs a skeleton.
    """

    def __init__(self, host: str, port: int, *, rate: float = 30.0, prefix: str = "/dancebox",
                 joint_names: list[str] | None = None, fmt: str = "dancebox", skeleton=None,
                 figure_height: float | None = None):
        try:
            from pythonosc import osc_bundle_builder, osc_message_builder
            from pythonosc.udp_client import UDPClient
        except ImportError:
            raise DanceboxError("OSC output needs python-osc (pip install python-osc), or set "
                                "[outputs] osc_host = \"\"") from None
        self._bundle_builder = osc_bundle_builder
        self._message_builder = osc_message_builder
        try:
            self._client = UDPClient(host, int(port))
        except OSError as exc:
            raise DanceboxError(f"OSC output to {host}:{port}: {exc}") from None
        self.address = (host, int(port))
        self.period = 1.0 / float(rate)
        self.prefix = prefix.rstrip("/")
        self.joint_names = list(joint_names or (skeleton.joint_names if skeleton is not None else []))
        self.preset = self._preset(fmt, skeleton, figure_height)
        self._next_time = 0.0
        self._next_names = 0.0
        self.sent = 0
        self.errors = 0

    def _preset(self, fmt: str, skeleton, figure_height: float | None):
        from .osc_formats import FIGURE_M, Layout, make_preset

        if skeleton is None and fmt in ("osceleton", "kinectv2", "vmc"):
            raise DanceboxError(f"OSC format {fmt!r} needs the song's skeleton")
        joints = len(self.joint_names)
        parents = np.asarray(skeleton.parents if skeleton is not None else np.arange(joints) - 1)
        offsets = np.asarray(skeleton.offsets if skeleton is not None else np.zeros((joints, 3)), np.float64)
        scale = FIGURE_M / figure_height if figure_height and figure_height > 0 else 1.0
        try:
            return make_preset(fmt, Layout(self.joint_names, parents, offsets, scale, self.prefix))
        except ValueError as exc:
            raise DanceboxError(str(exc)) from None

    def _message(self, address: str, values: list[Any]):
        builder = self._message_builder.OscMessageBuilder(address=address)
        for value in values:
            builder.add_arg(value)
        return builder.build()

    def send(self, frame, now: float | None = None) -> bool:
        """Send `frame` (a PoseFrame) if the rate allows; False when skipped or failed."""
        now = time.monotonic() if now is None else now
        if now < self._next_time:
            return False
        # A steady schedule while on time (no aliasing against the frame rate); far behind, restart it.
        late = now - self._next_time
        self._next_time = self._next_time + self.period if late < self.period else now + self.period
        with_names = now >= self._next_names
        if with_names:
            self._next_names = now + 1.0
        messages = [self._message(a, v) for a, v in self.preset.messages(frame, with_names)]
        datagrams = self._bundles(messages) if self.preset.bundle else messages
        try:
            for datagram in datagrams:
                self._client.send(datagram)
        except OSError as exc:  # no route, receiver's port closed: keep dancing, count it
            self.errors += 1
            if self.errors in (1, 100, 10000):
                log.warning("OSC output to %s:%d: %s (%d errors so far)", *self.address, exc, self.errors)
            return False
        self.sent += 1
        return True

    def _bundles(self, messages: list) -> list:
        """One bundle, or several of at most the preset's ``split_bytes`` each, in order."""
        limit = self.preset.split_bytes
        groups: list[list] = [[]]
        size = 16  # "#bundle\0" and the time tag
        for message in messages:
            length = 4 + message.size
            if limit and groups[-1] and size + length > limit:
                groups.append([])
                size = 16
            groups[-1].append(message)
            size += length
        out = []
        for group in groups:
            bundle = self._bundle_builder.OscBundleBuilder(self._bundle_builder.IMMEDIATELY)
            for message in group:
                bundle.add_content(message)
            out.append(bundle.build())
        return out

    def close(self) -> None:
        try:
            self._client._sock.close()
        except AttributeError:
            pass
