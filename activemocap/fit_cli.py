"""``activemocap fit observation-model``: learn the detector's errors by view and write the model file.

Heavy imports (the renderer, the detector link) happen in the handler.
"""

from __future__ import annotations


def register(subparsers) -> None:
    parser = subparsers.add_parser("fit", help="fit models from simulation (the detector's observation model)")
    sub = parser.add_subparsers(dest="fit_command", metavar="WHAT", required=True)
    p = sub.add_parser(
        "observation-model", help="render many views, run the real detector, fit its errors by view",
        description="Render the skinned human along orbits (several clips, distances and elevations; every yaw), run "
                    "each orbit through a fresh detector node in its own environment (venv-detect or "
                    "$ACTIVEMOCAP_DETECT_PYTHON), and fit per view bin and joint the pixel error spread, the miss "
                    "and left/right swap rates and the lift's error (docs/perception.md). Writes FILE (JSON, read "
                    "with observation.model = \"learned\" and planning.view_weights) and FILE's .md beside it "
                    "saying how it was made.")
    p.add_argument("--out", required=True, metavar="FILE.json", help="the model file to write")
    p.add_argument("--frames", type=int, default=40, metavar="N", help="frames per orbit, one turn (default 40)")
    p.add_argument("--seeds", type=int, default=1, metavar="N", help="N sets of orbits, seeds S..S+N-1 (default 1)")
    p.add_argument("--first-seed", type=int, default=0, metavar="S",
                   help="seed of the first set: the orbits' start bearings and the subject's looks (default 0)")
    p.add_argument("--clips", default=None, metavar="SPEC[,SPEC...]",
                   help="motions to film (default: dance, run_circle, ../shared/data/cmu/09_06.amc, walk)")
    p.add_argument("--samples", metavar="FILE.npz", default=None,
                   help="also save the raw frames (truth and detections) here, to refit without the detector")
    p.add_argument("--from-samples", metavar="FILE.npz[,FILE.npz...]", default=None,
                   help="fit from saved samples (several: together) instead of rendering and detecting")
    p.add_argument("--config", metavar="FILE", help="TOML config file over the built-in defaults ([camera], [detector])")
    p.set_defaults(func=run_fit_observation_model)


def run_fit_observation_model(args) -> int:
    import datetime
    import subprocess
    import sys
    import time
    from pathlib import Path

    import config as config_mod
    from activemocap import observation_fit as of
    from core.arguments import CliError, check_output_file, check_seed
    from core.files import atomic_write_text

    out = Path(args.out)
    if out.suffix != ".json":
        raise CliError(f"--out {out}: the model file's name must end in .json")
    check_output_file("--out", out)
    check_output_file("--samples", args.samples)
    check_seed("--first-seed", args.first_seed)
    if args.seeds < 1:
        raise CliError(f"--seeds: need at least 1, got {args.seeds}")
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    if args.frames < of.WARMUP_FRAMES + 4:
        raise CliError(f"--frames: need at least {of.WARMUP_FRAMES + 4}, got {args.frames}")
    clips = tuple(c for c in args.clips.split(",") if c) if args.clips else of.FIT_CLIPS
    t0 = time.perf_counter()
    if args.from_samples:
        files = [f for f in args.from_samples.split(",") if f]
        for f in files:
            if not Path(f).is_file():
                raise CliError(f"--from-samples {f}: no such file")
        samples = of.Samples.concatenate([of.Samples.load(f) for f in files])
        how = f"refitted from {', '.join(files)}"
    else:
        from activemocap.detector_link import DetectorLinkError

        cfg = config_mod.load(args.config)

        def progress(done: int, total: int) -> None:
            print(f"orbit {done}/{total} ({time.perf_counter() - t0:.0f} s)", file=sys.stderr, flush=True)

        try:
            samples = of.Samples.concatenate([of.collect(cfg, frames=args.frames, seed=seed, clips=clips, progress=progress)
                                              for seed in seeds])
        except DetectorLinkError as exc:
            raise CliError(f"the detector: {exc}") from None
        how = "rendered and detected"
        if args.samples:
            samples.save(args.samples)
    model = of.fit(samples)
    try:
        tree = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10,
                              cwd=Path(__file__).resolve().parents[1]).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        tree = ""
    found = int(model.frames.sum())
    meta = {"command": "activemocap " + " ".join(sys.argv[1:]),
            "made_utc": datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M"), "tree": tree, "how": how,
            "clips": list(clips), "frames_per_orbit": args.frames, "seeds": seeds, "samples": int(len(samples.orbit)),
            "found": found, "swapped": int(of.swapped_frames(samples).sum())}
    atomic_write_text(out, model.to_json(meta))
    atomic_write_text(out.with_suffix(".md"), _provenance(model, meta, of.view_table(model)))
    print(f"wrote {out} and {out.with_suffix('.md')}: {len(samples.orbit)} frames, found in {found}, "
          f"correlation {model.correlation_s:.2f} s ({time.perf_counter() - t0:.0f} s)")
    return 0


def _provenance(model, meta: dict, table: str) -> str:
    from activemocap import observation_fit as of

    return (
        "# The learned observation model\n\n"
        "What the detector (MediaPipe through the detector node, the config's `[detector]`: video mode and the zoomed "
        "second look) gets wrong, by view. Made by\n\n"
        f"```\n{meta['command']}\n```\n\n"
        f"on {meta['made_utc']} UTC, tree `{meta['tree']}` ({meta['how']}). The skinned human "
        "(`sim_bridge/render_human.py`) was rendered at the config's camera (1024x576, f = 512 px) along one-turn "
        f"orbits of {meta['frames_per_orbit']} frames at 5 Hz, the camera looking at the pelvis, for each clip "
        f"({', '.join(meta['clips'])}) at {', '.join(f'{d:g}' for d in of.DISTANCES_M)} m and "
        f"{', '.join(f'{e:g}' for e in of.ELEVATIONS_DEG)} degrees above the pelvis, each orbit through a fresh "
        f"node (its first {of.WARMUP_FRAMES} frames left out), seeds {', '.join(map(str, meta['seeds']))} (each its own start "
        f"bearings and looks): {meta['samples']} frames, the "
        f"person found in {meta['found']}, {meta['swapped']} of them with left and right swapped. The flight "
        "experiment's clips are walk, 07_05, 131_04 and 10_01 (walk appears here with other seeds and looks).\n\n"
        "Errors are against the clip's 15 joints (the ground truth a simulated observation starts from). Per cell and "
        "joint: `std_2d_px` the RMS pixel error per coordinate of the seen joints (swapped frames exchanged back), "
        "`joint_miss` zero confidence in a found frame, `frame_miss` nobody found, `swap` the found frames whose sided "
        f"joints fit {1 / of.SWAP_RATIO:g} times better exchanged, `confidence` the mean confidence of a seen joint, "
        "`std_3d_m` the lift's RMS error per coordinate after each frame's least-squares scale; each shrunk towards its "
        f"distance bin's figure as if {of.PRIOR_FRAMES:g} frames of it were in the cell. `correlation_s` "
        f"({model.correlation_s:.2f} s): the AR(1) time of the scaled pixel errors from frame to frame.\n\n"
        "Per cell: found frames, missed frames, swaps, the median over the joints of `std_2d_px`:\n\n" + table
    )

