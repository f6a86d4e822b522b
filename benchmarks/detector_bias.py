"""How much of the detector's pixel error is a fixed offset on the body? Fits and prints JSON.

Input: detector samples saved by ``activemocap fit observation-model --samples FILE.npz`` (the rendered
human seen along orbits, the detector's answer and the truth per frame). Per joint it fits one offset in
the torso's frame (:func:`core.joint_offsets.fit_offsets`: right, forward, up, metres) to the pixel errors
of the found, unswapped frames and reports the RMS pixel error per coordinate before and after the fitted
offset's shift is removed (``rms_px``, ``rms_unbiased_px``), the same for the lift (its error after each
frame's least-squares scale, in the torso's frame: ``lift_rms_m``, ``lift_offset_m``, ``lift_rms_unbiased_m``).
With two sample files the offsets are fitted on the first and scored on the second (``--test``), which is
what says whether they carry over to other clips and views.

``--out FILE.json`` writes the offsets (``{"offsets_m": (15, 3), "lift_offsets_m": (15, 3), ...}``), the
file that ``detector.joint_offsets_file`` reads.

Usage: ``python benchmarks/detector_bias.py SAMPLES.npz [--test OTHER.npz] [--out FILE.json]``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402


def camera_frame(samples):
    """(N, 15, 3) the true joints in each frame's camera frame (the orbits' cameras look at the pelvis)."""
    from core.camera import camera_looking_at, world_to_camera
    from core.skeleton import PELVIS

    cams = camera_looking_at(samples.camera_position_m, samples.joints_m[:, PELVIS])
    return world_to_camera(samples.joints_m, cams)


def scored(samples):
    """(seen (N, 15), keypoints, lift) with the swapped frames exchanged back (as the model fit does)."""
    from core.observation_model import MIRROR
    from activemocap.observation_fit import swapped_frames

    swap = swapped_frames(samples)
    kp = np.where(swap[:, None, None], samples.keypoints_px[:, MIRROR], samples.keypoints_px)
    conf = np.where(swap[:, None], samples.confidence[:, MIRROR], samples.confidence)
    lift = np.where(swap[:, None, None], samples.lift_m[:, MIRROR], samples.lift_m)
    lift_conf = np.where(swap[:, None], samples.lift_confidence[:, MIRROR], samples.lift_confidence)
    return conf > 0, kp, lift, lift_conf > 0


def lift_errors(samples, lift, lift_seen):
    """(N, 15, 3) the lift's error after each frame's least-squares scale, in the true torso frame, metres."""
    from core.joint_offsets import torso_frame

    truth = samples.truth_lift_m
    m = lift_seen.astype(float)[..., None]
    scale = np.sum(m * lift * truth, axis=(1, 2)) / np.maximum(np.sum(m * lift * lift, axis=(1, 2)), 1e-12)
    err = scale[:, None, None] * lift - truth
    return np.einsum("nab,nja->njb", torso_frame(truth), err)


def report(samples, offsets_m, lift_offsets_m, focal_px: float) -> dict:
    from core.joint_offsets import MAX_FIT_ERROR_PX, offset_pixels
    from core.skeleton import JOINT_NAMES

    seen, kp, lift, lift_seen = scored(samples)
    joints = camera_frame(samples)
    err = kp - samples.truth_px
    use = seen & (np.linalg.norm(err, axis=-1) < MAX_FIT_ERROR_PX)
    after = err - offset_pixels(joints, offsets_m, focal_px)
    lerr = lift_errors(samples, lift, lift_seen)
    lafter = lerr - lift_offsets_m

    def rms(e, mask, dims):
        return [float(np.sqrt(np.mean(e[mask[:, j], j] ** 2))) if mask[:, j].any() else 0.0 for j in range(len(JOINT_NAMES))]

    out = {}
    for j, name in enumerate(JOINT_NAMES):
        out[name] = {"rms_px": round(rms(err, use, 2)[j], 2), "rms_unbiased_px": round(rms(after, use, 2)[j], 2),
                     "lift_rms_m": round(rms(lerr, lift_seen, 3)[j], 4), "lift_rms_unbiased_m": round(rms(lafter, lift_seen, 3)[j], 4)}
    return out


def offsets_json(offsets: np.ndarray, lift_offsets: np.ndarray, meta: dict) -> str:
    """The offsets file's text (:func:`core.joint_offsets.load_joint_offsets` reads it), one joint a line."""
    from core.skeleton import JOINT_NAMES

    def rows(a: np.ndarray) -> str:
        return "[\n" + ",\n".join("  " + json.dumps(np.round(r, 4).tolist()) for r in a) + "\n ]"

    return ("{\n" + f' "schema": "activemocap.joint_offsets",\n "version": 1,\n "joints": {json.dumps(list(JOINT_NAMES))},\n'
            f' "offsets_m": {rows(offsets)},\n "lift_offsets_m": {rows(lift_offsets)},\n "meta": {json.dumps(meta)}\n}}\n')


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("samples", help="samples .npz of activemocap fit observation-model --samples (the offsets are fitted on it)")
    p.add_argument("--test", default=None, help="other samples .npz to score the fitted offsets on")
    p.add_argument("--focal-px", type=float, default=512.0, help="the samples' focal length, pixels (the config's camera)")
    p.add_argument("--out", default=None, help="write the offsets JSON here")
    args = p.parse_args(argv)
    from activemocap.observation_fit import Samples
    from core.joint_offsets import fit_offsets
    from core.skeleton import JOINT_NAMES

    train = Samples.load(args.samples)
    seen, kp, lift, lift_seen = scored(train)
    offsets = fit_offsets(camera_frame(train), kp - train.truth_px, seen, args.focal_px)
    lerr = lift_errors(train, lift, lift_seen)
    lift_offsets = np.array([lerr[lift_seen[:, j], j].mean(axis=0) if lift_seen[:, j].any() else np.zeros(3)
                             for j in range(len(JOINT_NAMES))])
    result = {"samples": args.samples, "frames": int(len(train.orbit)),
              "offsets_m": {n: [round(float(v), 4) for v in offsets[j]] for j, n in enumerate(JOINT_NAMES)},
              "lift_offsets_m": {n: [round(float(v), 4) for v in lift_offsets[j]] for j, n in enumerate(JOINT_NAMES)},
              "train": report(train, offsets, lift_offsets, args.focal_px)}
    if args.test:
        test = Samples.load(args.test)
        result["test_samples"] = args.test
        result["test"] = report(test, offsets, lift_offsets, args.focal_px)
    if args.out:
        Path(args.out).write_text(offsets_json(offsets, lift_offsets, {
            "command": "python benchmarks/detector_bias.py " + " ".join(sys.argv[1:] if argv is None else argv),
            "frames": int(len(train.orbit))}))
    print(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
