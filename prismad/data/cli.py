"""``prismad data ...``: generate the synthetic world's cache, look at a frame, convert nuScenes."""

from __future__ import annotations

import argparse

SPLITS = ("train", "val", "test", "turning")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "data", help="synthetic world: generate a cached split, show a frame",
        description="The embedded synthetic multi-camera driving world (PrismAD's default "
                    "dataset): render a split once into a memory-mapped cache, or draw one "
                    "frame's six views with a bird's-eye panel.")
    sub = p.add_subparsers(dest="data_command", metavar="ACTION")
    sub.required = True

    g = sub.add_parser(
        "generate", help="render a split into an on-disk cache",
        description="Simulate and render N scenes (20 s at 2 Hz, 40 frames each) of a split "
                    "into DIR: images.npy (uint8 memmap [N, 40, 6, H, W, 3]), targets.npz and "
                    "meta.json. Splits use disjoint seed ranges; 'turning' holds whole scenes "
                    "whose route turns at a junction (17 by default, like Turning-nuScenes).")
    g.add_argument("--split", choices=SPLITS, required=True)
    g.add_argument("--num-scenes", type=int, default=None,
                   help="scenes to generate (required except for --split turning)")
    g.add_argument("--out", required=True, metavar="DIR", help="output directory")
    g.add_argument("--config", default=None, metavar="NAME",
                   help="take the image size from a config (tiny, paper, xs or a .json)")
    g.add_argument("--height", type=int, default=None, help="image height (default: tiny's 96)")
    g.add_argument("--width", type=int, default=None, help="image width (default: tiny's 256)")
    g.add_argument("--scene-offset", type=int, default=0,
                   help="first scene index of the split to generate (for sharding)")
    g.add_argument("--ego-reaction", type=float, default=None, metavar="SECONDS",
                   help="the ego driver's reaction time to other actors (default: the world's, 0): "
                        "its IDM sees them as they were that long ago (docs/ARCHITECTURE.md, "
                        "'Ego driver reaction time'); recorded in meta.json")
    g.add_argument("--json", default=None, metavar="PATH", help="write the cache metadata here")
    g.add_argument("--no-progress", action="store_true", help="no progress bar")
    g.set_defaults(func=_generate)

    s = sub.add_parser(
        "show", help="draw the six views and a bird's-eye panel of one frame",
        description="Render one frame: the six cameras in a 2x3 grid (front row FRONT_LEFT, "
                    "FRONT, FRONT_RIGHT; back row BACK_LEFT, BACK, BACK_RIGHT) and a "
                    "bird's-eye panel with the map, boxes and the ego's ground-truth future.")
    s.add_argument("--split", choices=SPLITS, default="val")
    s.add_argument("--scene", type=int, default=0)
    s.add_argument("--frame", type=int, default=10)
    s.add_argument("--width", type=int, default=400, help="width of each camera view")
    s.add_argument("--out", required=True, metavar="PNG")
    s.add_argument("--json", default=None, metavar="PATH", help="write a summary of the frame")
    s.set_defaults(func=_show)

    n = sub.add_parser(
        "convert-nuscenes", help="convert a nuScenes split into the on-disk cache (needs the nuscenes extra)",
        description="Read a nuScenes split through nuscenes-devkit (tables, CAN bus and map "
                    "expansions) and write it once in the cache format the training and "
                    "evaluation code read: images resized/cropped to the model input "
                    "(images.npy memmap), targets.npz and meta.json. 'turning' is the "
                    "Turning-nuScenes subset of val (whole scenes whose ego heading spans >= 60 deg); "
                    "its counts are printed. Without --out, the cache goes where "
                    "--data nuscenes:ROOT@VERSION looks for it.")
    n.add_argument("--root", required=True, metavar="ROOT", help="nuScenes dataroot")
    n.add_argument("--version", choices=("v1.0-mini", "v1.0-trainval"), default="v1.0-trainval")
    n.add_argument("--split", choices=("train", "val", "turning"), required=True)
    n.add_argument("--out", default=None, metavar="DIR", help="output directory (default: the --data cache)")
    n.add_argument("--config", default=None, metavar="NAME",
                   help="take the image size from a config (tiny, paper, xs or a .json)")
    n.add_argument("--height", type=int, default=None, help="image height (default: tiny's 96)")
    n.add_argument("--width", type=int, default=None, help="image width (default: tiny's 256)")
    n.add_argument("--num-scenes", type=int, default=None, help="only the first N scenes of the split")
    n.add_argument("--json", default=None, metavar="PATH", help="write the cache metadata here")
    n.add_argument("--no-progress", action="store_true", help="no progress bar")
    n.set_defaults(func=_convert_nuscenes)


def _size(args) -> tuple[int, int]:
    from prismad.config import get_config

    if args.config and (args.height or args.width):
        raise ValueError("give either --config or --height/--width, not both")
    if args.config:
        cfg = get_config(args.config)
        return cfg.image_height, cfg.image_width
    h, w = args.height or 96, args.width or 256
    if h < 8 or w < 8:
        raise ValueError("--height and --width must be at least 8")
    return h, w


def _generate(args: argparse.Namespace) -> int:
    from prismad.errors import UserError, write_json
    from prismad.data.dataset import generate_split

    if args.split != "turning" and not args.num_scenes:
        raise UserError("--num-scenes is required for this split")
    if args.num_scenes is not None and args.num_scenes < 1:
        raise UserError("--num-scenes must be >= 1")
    from prismad.data.world import ego_reaction_seconds

    try:  # before anything is written
        ego_reaction = ego_reaction_seconds(args.ego_reaction, "--ego-reaction")
    except ValueError as exc:
        raise UserError(str(exc)) from None
    h, w = _size(args)
    meta = generate_split(args.split, args.num_scenes, args.out, h, w, seed_base=args.scene_offset,
                          progress=not args.no_progress, ego_reaction=ego_reaction)
    print(f"wrote {meta['num_scenes']} scenes ({meta['num_scenes'] * meta['frames_per_scene']} frames, "
          f"{h}x{w}) to {args.out}: {meta['bytes_per_scene'] / 1e6:.1f} MB per scene")
    write_json(args.json, meta)
    return 0


def _show(args: argparse.Namespace) -> int:
    from prismad.errors import UserError, write_json
    from prismad.data.show import render_overview

    if not 0 <= args.frame < 40:
        raise UserError("--frame must be in 0..39")
    if args.scene < 0:
        raise UserError("--scene must be >= 0")
    summary = render_overview(args.split, args.scene, args.frame, args.out, args.width)
    print(f"wrote {args.out}")
    write_json(args.json, summary)
    return 0


def _convert_nuscenes(args: argparse.Namespace) -> int:
    from prismad.errors import UserError, write_json
    from prismad.data.nuscenes import NuScenesConverter, convert_split, default_cache_dir, turning_scenes

    if args.num_scenes is not None and args.num_scenes < 1:
        raise UserError("--num-scenes must be >= 1")
    h, w = _size(args)
    conv = NuScenesConverter(args.root, args.version)
    out = args.out or default_cache_dir(args.root, args.version, args.split, h, w, args.num_scenes)
    meta = convert_split(args.root, args.version, args.split, out, h, w, args.num_scenes,
                         progress=not args.no_progress, converter=conv)
    if args.split in ("val", "turning"):
        t = turning_scenes(conv)
        meta["turning"] = t
        print(f"Turning-nuScenes ({t['rule']}): {t['turning_scenes']} of {t['val_scenes']} val scenes, "
              f"{t['turning_samples']} samples")
    print(f"wrote {meta['num_scenes']} scenes ({meta['num_scenes'] * meta['frames_per_scene']} frames, "
          f"{h}x{w}) to {out}: {meta['bytes_per_scene'] / 1e6:.1f} MB per scene; ego status from "
          f"CAN bus in {meta['ego_status_sources']['can_bus']} frames, from poses in "
          f"{meta['ego_status_sources']['poses']}")
    write_json(args.json, meta)
    return 0
