"""`fmae ingest ros2` throughput and peak memory: `python bench/ros2_ingest_bench.py [--minutes 10 60]`.

For each length: a synthetic drive (`fmae synth --format mcap`: 10 Hz, about 50 objects per frame,
a ring road of 400 lane segments) converted to an Autoware bag (TrackedObjects with
autoware_perception_msgs definitions, the ego as nav_msgs/Odometry, CDR written with rosbags,
one .mcap) and its map to a Lanelet2 OSM file; then `fmae ingest ros2` in a subprocess: frames/s,
windows/s, the multiple of real time (over the process's wall time, and over the ingest's own time
that its summary line gives, i.e. without the process start and imports), CPU of the process tree
and its peak RSS / PSS (sampled every 100 ms, as bench/mcap_ingest_bench.py does), and the
machine's load. `--memory-limit` is passed on (DuckDB's buffer pool, 128MB by default: the part of
the peak that grows with the database until it reaches that limit).

First, the decoders on the first 2000 messages of the first bag: microseconds per TrackedObjects and
per Odometry message for the direct columnar reader (fmae_eval/sources/ros2/cdr.py, the one ingest uses for
these layouts) and for rosbags' generated deserializer (what any other definition goes through),
each turned into the same columns.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from bench.mcap_ingest_bench import run  # noqa: E402


def convert(log: Path, bag: Path, osm: Path) -> tuple[int, int]:
    """The fmae-profile drive as an Autoware bag and a Lanelet2 map; (frames, lane segments)."""
    from mcap.reader import make_reader

    from fmae_eval.sources.mcap import profile
    from fmae_eval.sources.ros2 import msgs
    from fmae_eval.sources.ros2.topics import EGO_TOPIC, OBJECTS_TOPIC
    from fmae_eval.synth.ros2 import (
        BagWriter,
        odometry,
        track_uuid,
        tracked_objects,
        write_lanelet2,
    )

    store = msgs.typestore()
    writer = BagWriter(bag, chunk_size=4 << 20)
    writer.add(OBJECTS_TOPIC, msgs.TRACKED_OBJECTS)
    writer.add(EGO_TOPIC, msgs.ODOMETRY)
    frames = lanes = 0
    uuids: dict[str, object] = {}
    with open(log, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages():
            if channel.topic == profile.MAP_TOPIC:
                segments = json.loads(message.data)["lane_segments"]
                write_lanelet2(segments, osm)
                lanes = len(segments)
                continue
            frame = profile.FRAME_DECODER.decode(message.data)
            stamp, objects = frame.timestamp_ns, []
            for i, track in enumerate(frame.track_id):
                values = (frame.position_x[i], frame.position_y[i], frame.heading[i], frame.velocity_x[i],
                          frame.velocity_y[i])
                if track == "AV":
                    writer.write(EGO_TOPIC, stamp + 5_000_000, odometry(store, stamp, *values))
                else:
                    object_uuid = uuids.get(track) or uuids.setdefault(track, track_uuid(track))
                    objects.append((object_uuid, frame.object_type[i], *values))
            writer.write(OBJECTS_TOPIC, stamp + 50_000_000, tracked_objects(store, stamp, objects))
            frames += 1
    writer.close()
    return frames, lanes


def decoder_times(bag: Path, messages: int = 2000) -> str:
    """Microseconds per message: the direct reader and rosbags, TrackedObjects and Odometry."""
    from mcap.reader import make_reader

    from fmae_eval.ingest.logs.decoding import EGO, OBJECTS
    from fmae_eval.sources.ros2.decoders import AUTOWARE, _raw_objects, _raw_odometry

    channels, data = {}, {OBJECTS: [], EGO: []}
    with open(bag, "rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages():
            if channel.id not in channels:
                kind = OBJECTS if schema.name.endswith("TrackedObjects") else EGO
                channels[channel.id] = AUTOWARE.bind(kind, schema.name, schema.encoding, schema.data)
            bound = channels[channel.id]
            data[bound.kind].append((bound, message.data))
            if len(data[OBJECTS]) >= messages:
                break
    objects = sum(len(bound.raw_objects(d).uuids) for bound, d in data[OBJECTS]) / len(data[OBJECTS])
    ways = {OBJECTS: (lambda b, d: b.raw_objects(d), lambda b, d: _raw_objects(b._decode(d))),
            EGO: (lambda b, d: b.raw_odometry(d), lambda b, d: _raw_odometry(b._decode(d)))}
    out = []
    for kind, name in ((OBJECTS, f"TrackedObjects ({objects:.0f} objects)"), (EGO, "Odometry")):
        assert all(bound.fast for bound, _ in data[kind]), "the bench bag's definitions must take the direct reader"
        times = []
        for way in ways[kind]:
            start = time.perf_counter()
            for bound, d in data[kind]:
                way(bound, d)
            times.append((time.perf_counter() - start) / len(data[kind]) * 1e6)
        out.append(f"{name}: direct {times[0]:.0f} us, rosbags {times[1]:.0f} us ({times[1] / times[0]:.1f}x)")
    return "decoding per message: " + "; ".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, nargs="+", default=[10, 60])
    parser.add_argument("--keep", type=Path, default=None, help="folder to keep (and reuse) the bags in")
    parser.add_argument("--memory-limit", default=None, help="passed to fmae ingest ros2 (DuckDB's buffer pool)")
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}")
    fmae = [sys.executable, "-m", "fmae_eval"]
    with tempfile.TemporaryDirectory(prefix="fmae-ros2-bench-") as tmp:
        folder = args.keep or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        for minutes in args.minutes:
            bag, osm = folder / f"drive-{minutes:g}min.mcap", folder / f"drive-{minutes:g}min.osm"
            if not bag.exists() or not osm.exists():
                t0 = time.perf_counter()
                log = Path(tmp) / "profile.mcap"
                subprocess.run([*fmae, "synth", "--format", "mcap", "--duration", str(minutes * 60), "--seed", "7",
                                "--out", str(log)], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                frames, lanes = convert(log, bag, osm)
                log.unlink()
                print(f"{minutes:g} min: wrote a {bag.stat().st_size / 2**20:.0f} MiB bag ({frames} frames) and a "
                      f"Lanelet2 map of {lanes} lanelets in {time.perf_counter() - t0:.0f} s")
            if minutes == args.minutes[0]:
                print(decoder_times(bag))
            db = Path(tmp) / f"bench-{minutes:g}.duckdb"
            extra = ["--memory-limit", args.memory_limit] if args.memory_limit else []
            load_before = os.getloadavg()[0]
            elapsed, cpu, peak, output = run([*fmae, "ingest", "ros2", str(bag), "--map", str(osm), "--db", str(db),
                                              "--city", "bench", *extra])
            load_after = os.getloadavg()[0]
            frames = int(minutes * 60 * 10)
            summary = re.search(r"(\d+) windows ingested in ([0-9.]+) s", output)
            windows, own = (summary.group(1), float(summary.group(2))) if summary else ("?", float("nan"))
            print(f"{minutes:g} min: {elapsed:.1f} s wall, {frames / elapsed:.0f} frames/s, {windows} windows, "
                  f"{minutes * 60 / elapsed:.1f}x real time ({minutes * 60 / own:.1f}x over the ingest's own "
                  f"{own:.1f} s, without the process start), CPU {cpu:.1f} s, peak RSS {peak[0] / 2**20:.0f} MiB, "
                  f"PSS {peak[1] / 2**20:.0f} MiB, memory limit {args.memory_limit or '128MB (default)'}, "
                  f"load {load_before:.1f} -> {load_after:.1f}")
            db.unlink(missing_ok=True)


if __name__ == "__main__":
    main()
