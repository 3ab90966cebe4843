"""Fuzz the BVH reader with mutated shared files; print how many inputs raised anything but BvhError.

Seeds are the shared files of all three families (CMU salsa on the Daz skeleton, modern dance on
Character Creator's, Bandai Namco's game-exporter gestures), each cut to its hierarchy and a few
frames so one input costs about a millisecond. A seeded mutator (deterministic: input ``i`` of seed
``s`` is always the same bytes) applies 1-4 of: token swaps for hostile tokens (``'³'``, ``'٣'``,
``1e-320``, ``1e308``, ``nan``, braces, keywords), line deletion/duplication/swap, byte flips and
insertions, truncation, a joint nested thousands deep, a byte order mark, CRLF, a wrong frame count
or channel count.

Every input is read with :func:`appliance.motion.bvh.parse_bvh`; one that reads is then prepared
as the library prepares a file (dummy root folded, Y up, resampled to 30 fps, kinematics), so an
input that reads but breaks later counts as an escape too. The figure that must be 0 is the last
line's ``escapes``.

    python bench/fuzz_bvh.py                   # 100,000 inputs on every core
    python bench/fuzz_bvh.py --count 2000 --jobs 1 --seed 7 --show 5
"""

from __future__ import annotations

import argparse
import os
import random
import re
import sys
import time
import traceback
import warnings
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from appliance.errors import BvhError  # noqa: E402
from appliance.motion.bvh import load_bvh  # noqa: E402
from appliance.motion.skeleton import rooted_at_body, to_y_up  # noqa: E402

SEED_FILES = (
    "mocap/cmu_60_61_salsa/60_01_scaled.bvh",
    "mocap/cmu_005_modern_dance/005_03.bvh",
    "gestures/bandai_namco/dash_active_001.bvh",
    "gestures/bandai_namco/byebye_happy_001.bvh",
)
HOSTILE = ("", "³", "٣", "1e-320", "1e308", "-1e308", "1e400", "nan", "-inf", "inf", "{", "}", "{{", "JOINT",
           "End", "Site", "ROOT", "MOTION", "HIERARCHY", "CHANNELS", "OFFSET", "Frames:", "Frame", "Time:", "0",
           "-1", "7", "6", "3", "2", "99999999999", "0x10", "1_0", "+", "-", ".", "e5", "1e", "--1", "\ufeff",
           "\x00", "\u2028", "\x0c", "Xposition", "Zrotation", "xrotation", "0.0000001", "1e-5", "100000",
           "\u00a0", "١٢", "Ⅷ", "9" * 400)


def seed_texts(data: Path, frames: int = 6) -> list[str]:
    """Each seed file cut after its hierarchy and ``frames`` frames (the Frames: line adjusted)."""
    texts = []
    for rel in SEED_FILES:
        lines = (data / rel).read_text().splitlines()
        motion = next(i for i, line in enumerate(lines) if line.strip().upper() == "MOTION")
        head = lines[:motion + 1] + [f"Frames: {frames}", lines[motion + 2]]
        texts.append("\n".join(head + lines[motion + 3:motion + 3 + frames]) + "\n")
    return texts


def _deep_nesting(rng: random.Random, text: str) -> str:
    depth = rng.choice((50, 500, 1200, 3000))
    joint = "JOINT j\n{\nOFFSET 0 1 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n"
    inner = joint * depth + "End Site\n{\nOFFSET 0 1 0\n}\n" + "}\n" * depth
    at = text.find("JOINT")
    return text[:at] + inner + text[at:] if at >= 0 else inner + text


def _mutate_tokens(rng: random.Random, text: str) -> str:
    tokens = text.split(" ")
    for _ in range(rng.randint(1, 3)):
        tokens[rng.randrange(len(tokens))] = rng.choice(HOSTILE)
    return " ".join(tokens)


def _mutate_lines(rng: random.Random, text: str) -> str:
    lines = text.split("\n")
    i, j = rng.randrange(len(lines)), rng.randrange(len(lines))
    kind = rng.randrange(4)
    if kind == 0:
        del lines[i]
    elif kind == 1:
        lines.insert(i, lines[j])
    elif kind == 2:
        lines[i], lines[j] = lines[j], lines[i]
    else:
        lines[i] = lines[i].replace(" ", rng.choice(("\t", "  ", "", "\u3000")), 1)
    return "\n".join(lines)


def _mutate_header(rng: random.Random, text: str) -> str:
    value = rng.choice(("0", "1", "-3", "2.5", "³", "٣", "99999999", "1e-320", "1e308", "0.0", "nan", "1e-5",
                        "20", "0.0000001", " ", "1 2", "7", "+6"))
    key = rng.choice(("Frames:", "Frame Time:", "CHANNELS"))
    places = [m.end() for m in re.finditer(re.escape(key), text)]
    if not places:
        return text
    at = rng.choice(places)
    rest = text[at:].lstrip(" \t")
    cut = rest.find(" " if key == "CHANNELS" else "\n")
    return text[:at] + " " + value + (rest[cut:] if cut >= 0 else "")


_NUMBERS = re.compile(r"-?[0-9]+\.?[0-9]*(?:e-?[0-9]+)?")
ODD_VALUES = ("0", "-0", "1e9", "-1e9", "999999999", "1e-300", "360.5", "-7200", "1e5", "0.000001", "180", "-180")


def _mutate_number(rng: random.Random, text: str) -> str:
    """A number swapped for an odd but valid one: the file stays readable, the values get strange."""
    found = list(_NUMBERS.finditer(text))
    for match in rng.sample(found, min(len(found), rng.randint(1, 5))):
        text = text[:match.start()] + rng.choice(ODD_VALUES).ljust(match.end() - match.start()) + text[match.end():]
    return text


def mutate(rng: random.Random, text: str) -> bytes:
    """One mutated input from a seed text."""
    if rng.random() < 0.3:  # odd but readable: exercises the motion, not only the error paths
        text = _mutate_number(rng, text)
        return (rng.choice(("", "\ufeff")) + text).encode()
    for _ in range(1 if rng.random() < 0.4 else rng.randint(2, 4)):
        kind = rng.randrange(9)
        if kind == 0:
            text = _mutate_tokens(rng, text)
        elif kind == 1:
            text = _mutate_lines(rng, text)
        elif kind == 2:
            text = _mutate_header(rng, text)
        elif kind == 3 and rng.random() < 0.15:
            text = _deep_nesting(rng, text)
        elif kind == 4:
            text = text[:rng.randrange(len(text) + 1)]
        elif kind == 5:
            text = rng.choice(("\ufeff", "\r\n", "\t", " ", "")) + text.replace("\n", rng.choice(("\n", "\r\n", "\r")))
        elif kind == 6:
            at = rng.randrange(len(text) + 1)
            text = text[:at] + rng.choice(HOSTILE) + text[at:]
        else:
            data = bytearray(text.encode())
            for _ in range(rng.randint(1, 8)):
                if data:
                    data[rng.randrange(len(data))] = rng.randrange(256)
            return bytes(data)
    return text.encode()


def _reader():
    """parse_bvh, or (on a tree from before it existed, to compare) load_bvh through a file."""
    try:
        from appliance.motion.bvh import parse_bvh
        return lambda raw: parse_bvh(raw, "fuzz.bvh")
    except ImportError:
        path = Path(f"/tmp/fuzz_bvh_input_{os.getpid()}.bvh")

        def through_a_file(raw: bytes):
            path.write_bytes(raw)
            return load_bvh(path)
        return through_a_file


def check_one(raw: bytes, read=None) -> tuple[str, str] | None:
    """None when the input raises BvhError, ``("ok", "")`` when it reads and prepares cleanly, else
    the escape ``(kind, where)``."""
    try:
        motion = (read or _reader())(raw)
    except BvhError:
        return None
    except Exception as exc:  # noqa: BLE001 - what the fuzz counts
        return _escape("read", exc)
    try:
        prepared = to_y_up(rooted_at_body(motion)).resampled(30.0)
        prepared.world_positions(include_end_sites=True)
    except Exception as exc:  # noqa: BLE001
        return _escape("prepare", exc)
    return ("ok", "")


def _escape(stage: str, exc: BaseException) -> tuple[str, str]:
    frame = traceback.extract_tb(exc.__traceback__)[-1]
    return f"{stage}: {type(exc).__name__}", f"{Path(frame.filename).name}:{frame.lineno}: {str(exc)[:80]}"


def run_range(job: tuple[list[str], int, int, int]) -> tuple[Counter, dict, int]:
    """Inputs ``start`` to ``stop`` of ``seed``: escapes by kind (and ``"read"``: inputs that read,
    not an escape), one example of each, inputs tried."""
    texts, seed, start, stop = job
    escapes: Counter = Counter()
    examples: dict[str, tuple[int, str]] = {}
    warnings.simplefilter("ignore")  # overflow warnings of absurd but in-range values are not errors
    read = _reader()
    for i in range(start, stop):
        rng = random.Random(seed * 1_000_003 + i)
        raw = mutate(rng, rng.choice(texts))
        escape = check_one(raw, read)
        if escape == ("ok", ""):
            escapes["ok"] += 1
        elif escape is not None:
            escapes[escape[0]] += 1
            examples.setdefault(escape[0], (i, escape[1]))
    return escapes, examples, stop - start


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--count", type=int, default=100_000, help="inputs to try (default 100000)")
    parser.add_argument("--seed", type=int, default=0, help="mutation seed (default 0)")
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="worker processes (default: all cores)")
    parser.add_argument("--frames", type=int, default=6, help="frames kept of each seed file (default 6)")
    parser.add_argument("--show", type=int, default=0, metavar="N", help="write the first N escaping inputs to /tmp")
    args = parser.parse_args(argv)
    from _data import data_dir

    texts = seed_texts(data_dir(), args.frames)
    started = time.perf_counter()
    chunk = 500
    jobs = [(texts, args.seed, a, min(a + chunk, args.count)) for a in range(0, args.count, chunk)]
    escapes: Counter = Counter()
    examples: dict[str, tuple[int, str]] = {}
    done = 0
    if args.jobs > 1:
        import multiprocessing

        with multiprocessing.get_context("fork").Pool(args.jobs) as pool:
            results = pool.imap_unordered(run_range, jobs)
            for found, example, n in results:
                escapes.update(found)
                for k, v in example.items():
                    examples.setdefault(k, v)
                done += n
    else:
        for job in jobs:
            found, example, n = run_range(job)
            escapes.update(found)
            for k, v in example.items():
                examples.setdefault(k, v)
            done += n
    seconds = time.perf_counter() - started
    readable = escapes.pop("ok", 0)
    for kind, count in escapes.most_common():
        index, where = examples[kind]
        print(f"  {count:6d} {kind} (first: input {index}, {where})")
        if args.show:
            rng = random.Random(args.seed * 1_000_003 + index)
            Path(f"/tmp/fuzz_bvh_{index}.bvh").write_bytes(mutate(rng, rng.choice(texts)))
            print(f"         written to /tmp/fuzz_bvh_{index}.bvh")
    total = sum(escapes.values())
    print(f"fuzz_bvh: {done} inputs (seed {args.seed}, {len(SEED_FILES)} seed files of 3 families), "
          f"{readable} read and prepared, the others raised BvhError but for "
          f"escapes (exceptions other than BvhError) {total}; {seconds:.1f} s on {args.jobs} process(es), "
          f"{1e3 * seconds * max(1, args.jobs) / max(1, done):.2f} ms per input per process")
    return 1 if total else 0


if __name__ == "__main__":
    sys.exit(main())
