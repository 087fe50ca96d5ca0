"""Reads an aerotouch Rerun recording with PyPI's rerun-sdk (an independent reader of the
.rrd format) and checks it holds what the viewer's layout expects, at plausible rates.

    python3 tests/python/check_rrd.py FILE.rrd --kind live|lockstep [--min-span S] [--vehicle NAME] [--haptic S]

Prints one JSON object (per-entity row counts, the time span, rates) and exits 0 when every
check holds, 1 with the failed checks on stderr otherwise.
"""

import argparse
import collections
import json
import sys

import pyarrow as pa
from rerun.experimental import RrdReader

# entity -> the component column that counts its samples
SERIES = [
    "plots/force/f",
    "plots/force/f_d",
    "plots/depth/s_z",
    "plots/depth/s_z_d",
    "plots/tool_pitch_deg",
    "plots/mode",
] + [f"plots/error/{g}/{a}" for g in ("e_s_t", "e_s_r") for a in "xyz"]
SCENE = {
    "world/vehicle": "Transform3D:translation",
    "world/vehicle/arm": "LineStrips3D:strips",
    "world/vehicle/tool": "Points3D:positions",
    "world/vehicle/force": "Arrows3D:vectors",
    "world/vehicle/f_d": "Arrows3D:vectors",
    "world/vehicle/camera": "Transform3D:mat3x3",
    "world/setpoint": "Points3D:positions",
}
CAMERA = {
    "world/vehicle/camera/image": "Image:buffer",
    "world/vehicle/camera/image/points": "Points2D:positions",
    "world/vehicle/camera/image/desired": "LineStrips2D:strips",
    "world/vehicle/camera/surface": "LineStrips3D:strips",
}
STATIC = {
    "world": "ViewCoordinates:xyz",
    "world/vehicle/body": "Boxes3D:half_sizes",
    "world/vehicle/camera": "Pinhole:image_from_camera",
}
# A haptic device's loop on the ground (`aerotouch-ground haptic`); f_d_asked only while
# engaged.
HAPTIC = ["plots/haptic/handle_mm", "plots/haptic/reflected", "plots/haptic/felt", "plots/haptic/energy_mj"]
# Throttle rates of aerotouch-viz (Throttle::SERIES_HZ, SCENE_HZ, FEATURES_HZ, IMAGE_HZ,
# HAPTIC_HZ).
SERIES_HZ, SCENE_HZ, FEATURES_HZ, IMAGE_HZ, HAPTIC_HZ = 25.0, 10.0, 10.0, 1.0, 50.0


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("path")
    ap.add_argument("--kind", choices=["live", "lockstep"], required=True, help="for the report; both are checked alike")
    ap.add_argument("--min-span", type=float, default=10.0, help="shortest acceptable time span, s")
    ap.add_argument("--vehicle", help="a fleet's recording: check this vehicle's entities (under NAME/)")
    ap.add_argument("--haptic", type=float, help="also the haptic series, spanning at least this many seconds")
    args = ap.parse_args()

    reader = RrdReader(args.path)
    recordings = reader.recordings()
    failures = []
    if len(recordings) != 1:
        failures.append(f"{len(recordings)} recordings in the file, expected 1")
    if not reader.blueprints():
        failures.append("no blueprint: the viewer would open with its own layout")

    counts = collections.Counter()  # (entity, column) -> non-null temporal rows
    static = set()  # (entity, column) logged as static
    times = collections.defaultdict(list)  # entity -> [min_ns, max_ns]
    for chunk in reader.stream():
        entity = chunk.entity_path.lstrip("/")
        if args.vehicle:
            if not entity.startswith(args.vehicle + "/"):
                continue
            entity = entity[len(args.vehicle) + 1 :]
        batch = chunk.to_record_batch()
        names = batch.schema.names
        if chunk.is_static:
            static.update((entity, n) for n in names)
            continue
        for n in names:
            if ":" in n:
                counts[(entity, n)] += batch.num_rows - batch.column(n).null_count
        if "time" in names:
            t = batch.column("time").cast(pa.int64()).to_pylist()
            t = [v for v in t if v is not None]
            if t:
                span = times[entity]
                times[entity] = [min(span[0], min(t)), max(span[1], max(t))] if span else [min(t), max(t)]

    f_span = times.get("plots/force/f")
    span_s = (f_span[1] - f_span[0]) / 1e9 if f_span else 0.0
    if span_s < args.min_span:
        failures.append(f"the force series spans {span_s:.1f} s, expected at least {args.min_span} s")

    def rate_check(entity, column, hz, low=0.5, span_s=span_s):
        n = counts[(entity, column)]
        expected = hz * span_s
        # At most the throttle rate (+2 for the ends and mode changes per second), at least
        # `low` of it (features can be lost, the state estimate can be stale).
        if not (low * expected <= n <= 1.05 * expected + 2 + 0.2 * span_s):
            failures.append(f"{entity} ({column}): {n} samples over {span_s:.1f} s, expected about {expected:.0f}")
        return n

    report = {"file": args.path, "kind": args.kind, "span_s": round(span_s, 2), "entities": {}}
    for e in SERIES:
        # e_s,t and e_s,r exist only while servoing; s_z only with features.
        low = 0.2 if e.startswith("plots/error") or e == "plots/depth/s_z" else 0.8
        report["entities"][e] = rate_check(e, "Scalars:scalars", SERIES_HZ, low)
    for e, c in SCENE.items():
        report["entities"][e] = rate_check(e, c, SCENE_HZ, 0.5)
    # Both have the camera: the live one from the agent, the lockstep one from the rendered
    # frames (pixels mode) it ran its extractor on.
    for e, c in CAMERA.items():
        hz = IMAGE_HZ if e.endswith("/image") else FEATURES_HZ
        report["entities"][e] = rate_check(e, c, hz, 0.2)
    for e, c in STATIC.items():
        if (e, c) not in static:
            failures.append(f"{e}: no static {c}")
    if args.haptic is not None:
        h_span = times.get("plots/haptic/handle_mm")
        h_span_s = (h_span[1] - h_span[0]) / 1e9 if h_span else 0.0
        report["haptic_span_s"] = round(h_span_s, 2)
        if h_span_s < args.haptic:
            failures.append(f"the haptic series spans {h_span_s:.1f} s, expected at least {args.haptic} s")
        for e in HAPTIC:
            report["entities"][e] = rate_check(e, "Scalars:scalars", HAPTIC_HZ, 0.8, h_span_s)
        e = "plots/haptic/f_d_asked"
        report["entities"][e] = rate_check(e, "Scalars:scalars", HAPTIC_HZ, 0.5, h_span_s)
    events = counts[("events", "TextLog:text")]
    report["entities"]["events"] = events
    if events < 3:
        failures.append(f"events: {events} mode changes logged, expected at least 3 (hover → align → approach → track …)")

    print(json.dumps(report, indent=1))
    if failures:
        for f in failures:
            print("FAIL:", f, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
