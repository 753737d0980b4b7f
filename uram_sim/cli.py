"""The ``uram-sim`` command line."""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from uram_sim.city.cityfile import save_city
from uram_sim.city.cuboids import CuboidCity, cuboid_city
from uram_sim.city.mesh import MESH_FORMATS, export_city_meshes
from uram_sim.city.model import City, CityError
from uram_sim.city.procedural import STYLE_NAMES, ProceduralCityConfig, generate_city
from uram_sim.city.sources import SOURCE_HELP, load_source
from uram_sim.city.stats import TileSetStats, stats_table, tile_set_stats
from uram_sim.city.tiling import TilingConfig, tile_city
from uram_sim.fileio import atomic_write_text
from uram_sim.training_log import write_training_log

DATASET_LAYOUTS = ("uram-150", "fixture")  # the plans `dataset build` knows: the paper's, and a tiny one for tests


class UsageError(Exception):
    """A bad command-line value; the message says which and how to fix it."""


def _city_summary(city: City) -> str:
    cub = cuboid_city(city)
    w, h = city.size_m
    heights = sorted(b.height_m for b in city.buildings)
    built = sum(b.area_m2 for b in city.buildings) / city.area_m2
    median = heights[len(heights) // 2] if heights else float("nan")
    return (
        f"{city.name}: {len(city.buildings)} buildings on {w:.0f} m × {h:.0f} m, built fraction "
        f"{built:.3f}, median height {median:.1f} m, {len(cub.boxes)} boxes "
        f"(IoU mean {cub.mean_iou:.3f}, worst {cub.worst_iou:.3f}); source {city.source}"
    )


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None


def _positive(text: str) -> float:
    value = _number(text)
    if not (value > 0 and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"{text!r} must be a positive finite number")
    return value


def _share(text: str) -> float:
    """An argparse type: a share in [0, 1]."""
    value = _number(text)
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be between 0 and 1 (0.5 for half, not 50)")
    return value


def _positive_share(text: str) -> float:
    """An argparse type: a share in (0, 1]."""
    value = _share(text)
    if value == 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be a share in (0, 1], e.g. 0.002")
    return value


def _whole_number(minimum: int, what: str):
    """An argparse type: a whole number of at least ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number; write e.g. {max(minimum, 2)}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"{text!r} must be at least {minimum}{what}")
        return value

    return parse


_count = _whole_number(1, "")  # steps, threads, workers, scenes …
_seed = _whole_number(0, " (seeds are non-negative)")


def cmd_generate(args: argparse.Namespace) -> None:
    cfg = ProceduralCityConfig(
        style=args.style,
        seed=args.seed,
        size_m=(args.size_m, args.size_m),
        block_size_m=tuple(args.block_size_m) if args.block_size_m else None,
        street_width_m=args.street_width_m,
        jitter_m=args.jitter_m,
        rotation_deg=args.rotation_deg,
        name=args.name,
    )
    city = generate_city(cfg)
    save_city(city, args.out)
    print(_city_summary(city))
    print(f"wrote {args.out}")


def _tiling(args: argparse.Namespace) -> TilingConfig:
    return TilingConfig(tile_m=args.tile_m, stride_m=args.stride_m, min_built_fraction=args.min_built_fraction)


def cmd_import(args: argparse.Namespace) -> None:
    tiling = _tiling(args)  # its settings are checked before anything is written
    city, lines = load_source(args.source)
    for line in lines:
        print(line)
    out = Path(args.out_dir)
    save_city(city, out / f"{city.name}.json")
    result = tile_city(city, tiling)
    tiles_dir = out / "tiles"
    for tile in result.tiles:
        save_city(tile, tiles_dir / f"{tile.name}.json")
    stats = tile_set_stats(args.source, result.tiles)
    report = "\n".join(
        [
            f"# {city.name}",
            "",
            *[f"- {line}" for line in lines],
            f"- {result.line(args.source)}",
            "",
            stats_table([stats]),
            "",
            f"Attribution: {city.attribution}",
            "",
        ]
    )
    atomic_write_text(out / "summary.md", report)
    print(_city_summary(city))
    print(result.line(args.source))
    print(f"wrote {out / (city.name + '.json')}, {len(result.tiles)} tiles in {tiles_dir}, {out / 'summary.md'}")


def cmd_show(args: argparse.Namespace) -> None:
    from uram_sim.viz.city_plot import plot_city_png

    city, _ = load_source(args.city)
    plot_city_png(city, args.png)
    print(_city_summary(city))
    print(f"wrote {args.png}")


def _tiles_of(spec: str, args: argparse.Namespace) -> tuple[str, list[City]]:
    path = Path(spec)
    if path.is_dir():
        files = sorted(path.glob("*.json"))
        if not files:
            raise UsageError(f"{spec}: folder holds no city .json files")
        return f"{path.name}/", [load_source(str(f))[0] for f in files]
    if spec.startswith("procedural:") and spec.count(":") == 1:
        return f"{spec} (seeds 0-{args.seeds - 1})", [load_source(f"{spec}:{seed}")[0] for seed in range(args.seeds)]
    city, _ = load_source(spec)
    label = spec if ":" in spec else path.name
    if max(city.size_m) <= args.tile_m * 1.001:
        return label, [city]
    return label, list(tile_city(city, _tiling(args)).tiles)


def cmd_stats(args: argparse.Namespace) -> None:
    rows: list[TileSetStats] = []
    for spec in args.sources:
        label, tiles = _tiles_of(spec, args)
        rows.append(tile_set_stats(label, tiles))
    table = stats_table(rows)
    print(table)
    if args.markdown:
        atomic_write_text(args.markdown, table + "\n")
        print(f"wrote {args.markdown}")


def cmd_mesh(args: argparse.Namespace) -> None:
    suffix = Path(args.out).suffix.lower()
    if args.format == "ply" and suffix in (".ply", ".obj", ".glb"):
        raise UsageError(f"--out {args.out}: ply meshes go to a folder, one file per part; name a folder")
    if args.format != "ply" and suffix != f".{args.format}":
        raise UsageError(f"--out {args.out}: a {args.format} file should end in .{args.format} (or pass --format)")
    city, _ = load_source(args.city)
    paths = export_city_meshes(city, args.out, fmt=args.format, geometry=args.geometry)
    print(f"wrote {len(paths)} file(s): {paths[0] if len(paths) == 1 else args.out}")


def _floats(text: str) -> tuple[float, ...]:
    """Comma-separated finite numbers; ``()`` when ``text`` is not such a list."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        return ()
    return values if all(math.isfinite(v) for v in values) else ()


def _point(text: str) -> tuple[float, float, float]:
    values = _floats(text)
    if len(values) != 3:
        raise UsageError(f"{text!r} is not a point; write x,y,z in metres, e.g. 20,30,25")
    return values  # type: ignore[return-value]


def _numbers(text: str) -> tuple[float, ...]:
    """An argparse type: a comma-separated list of non-negative numbers, e.g. ``0.005,0.02``."""
    values = _floats(text)
    if not values or min(values) < 0:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a comma-separated list of non-negative numbers, e.g. 1,2 or 0.005,0.02"
        )
    return values


def _multipliers(text: str) -> tuple[int, ...]:
    """An argparse type: the five positive channel multipliers of the UNet's stem and encoder
    stages, e.g. ``1,2,4,8,8``."""
    values = _floats(text)
    if len(values) != 5 or any(v < 1 or v != int(v) for v in values):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not five positive whole multipliers (stem and four encoder stages); write e.g. 1,2,4,8,8"
        )
    return tuple(int(v) for v in values)


def cmd_fly(args: argparse.Namespace) -> None:
    from uram_sim.sim.flight import DroneSim, TrackerConfig
    from uram_sim.sim.scene import DepthCameraConfig, SceneConfig, compile_scene

    city, _ = load_source(args.city)
    waypoints = [_point(p) for p in args.waypoints.split(";") if p.strip()]
    start = _point(args.start) if args.start else None
    if start is None:
        if len(waypoints) < 2:
            raise UsageError("give --start x,y,z, or at least two waypoints (the first is the start)")
        start, waypoints = waypoints[0], waypoints[1:]
    below = [p for p in (start, *waypoints) if p[2] <= 0]
    if below:
        raise UsageError(f"{below[0]} is not above the ground: give each point a height z > 0 m")
    camera = DepthCameraConfig(backend=args.camera_backend, rate_hz=args.camera_rate_hz)
    scene = compile_scene(city, config=SceneConfig(camera=camera))
    # the boxes the physics was compiled from (a large city's cuboids take seconds to make again)
    box = CuboidCity(scene.boxes, iou_by_building={}).box_holding(start)
    if box is not None:
        raise UsageError(
            f"the start {start} is inside building {box.building_id!r} (up to {box.z_max_m:g} m): "
            "start in free space, e.g. above its roof"
        )
    with DroneSim(scene, TrackerConfig(max_speed_mps=args.speed_mps)) as sim:
        sim.reset(start)
        result = sim.fly_waypoints(waypoints)
    summary = result.summary() | {
        "city": city.name,
        "start_m": list(start),
        "waypoints_m": [list(w) for w in waypoints],
        "camera_backend": sim.camera.name if sim.camera else None,
    }
    if args.trajectory_out:
        result.trajectory.to_csv(args.trajectory_out)
    if args.summary_out:
        atomic_write_text(args.summary_out, json.dumps(summary, indent=1) + "\n")
    if args.video:
        from uram_sim.viz.video import write_flight_video

        write_flight_video(
            scene, result.trajectory, result.frames, args.video, waypoints_m=np.array([start, *waypoints])
        )
    print(
        f"{result.outcome.value}: {result.distance_m:.1f} m in {result.sim_time_s:.1f} s simulated, "
        f"{result.wall_time_s:.2f} s wall ({summary['real_time_factor']}x real time), "
        f"{len(result.frames)} depth frames" + (f"; hit {result.crash_with}" if result.crash_with else "")
    )
    for label, path in (
        ("trajectory", args.trajectory_out),
        ("summary", args.summary_out),
        ("video", args.video),
    ):
        if path:
            print(f"wrote {label} {path}")


def _report(text: str, result: dict, json_out: str | None) -> None:
    """Print a benchmark's table and write its JSON (atomically) if asked."""
    print(text)
    if json_out:
        atomic_write_text(json_out, json.dumps(result, indent=1) + "\n")
        print(f"wrote {json_out}")


def cmd_bench_sim(args: argparse.Namespace) -> None:
    from uram_sim.bench.sim_speed import SimBenchConfig, run_sim_benchmark, sim_benchmark_markdown

    city, _ = load_source(args.city)
    result = run_sim_benchmark(city, SimBenchConfig(laps=args.laps, repeats=args.repeats))
    text = sim_benchmark_markdown(result)
    _report(text, result, args.json_out)
    if args.markdown_out:
        atomic_write_text(args.markdown_out, text + "\n")
        print(f"wrote {args.markdown_out}")


def cmd_dataset_build(args: argparse.Namespace) -> None:
    from dataclasses import fields, replace

    from uram_sim.radio.dataset import (
        DATASETS_DIR,
        DatasetConfig,
        Quality,
        build_dataset,
        fixture_config,
        load_manifest,
        manifest_config,
    )

    folder = Path(args.out_dir) if args.out_dir else None
    existing = (folder or DATASETS_DIR / args.name) / "manifest.json"
    layout = args.layout or (args.name if args.name in DATASET_LAYOUTS else None)
    if layout is None and not existing.is_file():
        # a typo would otherwise plan (and start tracing) a new full-size dataset
        raise UsageError(
            f"--name {args.name!r}: no dataset at {existing.parent} to continue, and {args.name!r} is not a "
            f"layout ({', '.join(DATASET_LAYOUTS)}). Check the name (built: {_built_datasets()}), "
            f"or plan a new dataset of that name with --layout uram-150 or --layout fixture"
        )
    cfg = replace(fixture_config() if layout == "fixture" else DatasetConfig(), name=args.name)
    if existing.is_file():
        # a dataset goes on as it was planned (its own ray budgets), not as a layout's defaults would
        manifest = load_manifest(existing.parent)
        planned = replace(manifest_config(manifest), name=args.name)
        layout_fields = [f.name for f in fields(cfg) if f.name != "quality"]  # budgets may be raised by flags
        differ = [name for name in layout_fields if getattr(cfg, name) != getattr(planned, name)]
        if args.layout and differ:
            raise UsageError(
                f"--layout {args.layout}: {existing.parent} was planned with another layout (its "
                f"{', '.join(differ)} differ). Leave --layout out to continue it, or build the new "
                "layout under another --name or --out-dir"
            )
        rays = {s["samples_per_tx"] for s in manifest["scenes"]}
        # what a built dataset's fields were traced with: another value would trace them two ways
        for flag, given, same, planned_as in (
            ("--samples", args.samples, rays == {int(args.samples or 0)}, f"{sorted(rays)} rays per transmitter"),
            (
                "--tx-per-call",
                args.tx_per_call,
                args.tx_per_call == planned.radio.tx_per_call,
                f"{planned.radio.tx_per_call} transmitter(s) per solver call",
            ),
        ):
            if given is not None and not same:
                raise UsageError(
                    f"{existing.parent} was planned with {planned_as}; a build cannot change that ({flag} "
                    f"{given:g}). Build a new dataset with --name or --out-dir, or leave {flag} out to continue "
                    "this one"
                )
        cfg = planned
    if args.tx_per_call is not None:
        cfg = replace(cfg, radio=replace(cfg.radio, tx_per_call=args.tx_per_call))
    if args.tx_per_scene is not None or args.samples is not None:
        quality = {
            k: Quality(
                q.tx_per_scene if args.tx_per_scene is None else args.tx_per_scene,
                int(q.samples_per_tx if args.samples is None else args.samples),
                max(q.runs, 2),
            )
            for k, q in cfg.quality.items()
        }
        cfg = replace(cfg, quality=quality)
    manifest = build_dataset(
        cfg,
        folder,
        workers=args.workers,
        executor=args.executor,
        splits=args.splits.split(","),
        max_scenes=args.max_scenes,
        retrace=[v for v in (args.retrace or "").split(",") if v],
        drjit_threads=args.drjit_threads,
    )
    built = sum(1 for s in manifest["scenes"] if s.get("sha256") and s["tx_done"] >= s["tx_count"])
    print(
        f"{manifest['name']}: {built} of {len(manifest['scenes'])} scenes built; "
        f"{manifest.get('build', {}).get('seconds', 0) / 3600:.2f} h of tracing so far"
    )


def cmd_dataset_info(args: argparse.Namespace) -> None:
    from uram_sim.radio.dataset import dataset_summary, load_manifest

    folder = _dataset_folder(args.name, "dataset")
    manifest = load_manifest(folder)
    print(
        f"{manifest['name']} ({folder}): {len(manifest['scenes'])} scenes, {len(manifest['episodes'])} episodes, "
        f"grid {manifest['grid']['shape']} × {manifest['grid']['cell_m']} m, "
        f"layers {manifest['grid']['layer_heights_m']} m"
    )
    radio = manifest["config"]["radio"]
    print(
        f"  traced at {radio['frequency_hz'] / 1e9:g} GHz, max depth {radio['max_depth']}, diffraction "
        f"{'on' if radio['diffraction'] else 'off'}, materials {radio['materials']}, "
        f"{radio['tx_per_call']} transmitter(s) a solver call"
    )
    for split, s in dataset_summary(manifest).items():
        rms = "–" if s["rms_db_half_median"] is None else f"{s['rms_db_half_median']:.2f} dB"
        print(
            f"  {split}: {s['built']}/{s['scenes']} scenes built, {s['tx']} transmitters, "
            f"{s['samples_per_tx']:.0e} rays/tx, half-budget RMS {rms}; sources {s['sources']}"
        )


def cmd_dataset_verify(args: argparse.Namespace) -> None:
    from uram_sim.radio.dataset import verify_dataset

    for line in verify_dataset(_dataset_folder(args.name, "dataset"), require_complete=not args.partial):
        print(line)
    print("ok")


def cmd_bench_radio(args: argparse.Namespace) -> None:
    from uram_sim.bench.radio_speed import radio_benchmark_markdown, run_radio_benchmark

    city, _ = load_source(args.city)
    result = run_radio_benchmark(city, samples_per_tx=int(args.samples), tx_count=args.tx)
    _report(radio_benchmark_markdown(result), result, args.json_out)


def _given(**settings: Any) -> dict[str, Any]:
    """The settings given on the command line (not ``None``): the rest keep their config's default."""
    return {name: value for name, value in settings.items() if value is not None}


def cmd_train_recon(args: argparse.Namespace) -> None:
    from uram_sim.radio.dataset import dataset_dir, load_manifest
    from uram_sim.recon.free_space import FreeSpaceConfig
    from uram_sim.recon.train import TrainConfig, recalibrate, train_bayes_unet
    from uram_sim.recon.unet import UNetConfig

    if args.recalibrate:
        from uram_sim.recon.registry import RECONSTRUCTORS

        path = Path(args.out_dir) / "model.pt"
        if not path.is_file():
            raise UsageError(f"--recalibrate: no {path} to recalibrate; train it first with --out-dir {args.out_dir}")
        _check_loads(RECONSTRUCTORS, f"bayes_unet@{path}", path, "--recalibrate")
        stats = recalibrate(path, threads=args.threads)
        print(
            f"recalibrated {path}: η = {stats['eta']:.3g}, validation calibration error {stats['ece']:.3f}, "
            f"90 % interval coverage {100 * stats['coverage90']:.1f} %"
        )
        return
    cfg = TrainConfig(
        dataset=args.dataset,
        out_dir=args.out_dir,
        epochs=args.epochs,
        batch_size=args.batch_size,
        learning_rate=args.lr,
        trajectory_mask_prob=args.trajectory_mask_prob,
        iid_keep_min=args.iid_keep_min,
        augment=not args.no_augment,
        nll_beta=args.nll_beta,
        train_scenes=args.train_scenes,
        **_given(floor_share=args.floor_share),
        unet=UNetConfig(
            # the network's altitude channels are the dataset's layers (main() checked the dataset)
            layers=len(load_manifest(dataset_dir(args.dataset))["grid"]["layer_heights_m"]),
            width=args.width,
            multipliers=args.multipliers or UNetConfig.multipliers,
            fill_sigmas=() if args.no_fill else UNetConfig.fill_sigmas,
            convs_per_stage=args.convs_per_stage,
            free_space=FreeSpaceConfig() if args.free_space else None,
        ),
        threads=args.threads,
        seed=args.seed,
    )
    stats = train_bayes_unet(cfg, resume=not args.restart)
    print(
        f"trained {args.out_dir}/model.pt: validation RMSE {stats['val_rmse']:.4f} (normalised), "
        f"η = {stats['eta']:.3g}, 90 % interval coverage {100 * stats['coverage90']:.1f} %"
    )


def cmd_bench_recon(args: argparse.Namespace) -> None:
    from uram_sim.bench.recon_offline import OfflineBenchConfig, run_and_report

    settings = _given(iid_fractions=args.iid, trajectory_km=args.flight_km, geometry_visible=args.geometry)
    cfg = OfflineBenchConfig(
        dataset=args.dataset,
        reconstructors=tuple(args.reconstructors.split(",")),
        max_maps=args.max_maps,
        floor_gain_db=args.floor_db,
        seed=args.seed,
        latency_repeats=args.latency_repeats,
        **settings,
    )
    run_and_report(cfg, args.out_dir, store_dir=args.out_dir)


def cmd_train_gp_dkl(args: argparse.Namespace) -> None:
    from uram_sim.recon.gp_dkl import DKLConfig, feature_spread, pretrain_gp_dkl_ensemble, save_gp_dkl
    from uram_sim.recon.train import load_maps

    maps, grid = load_maps(args.dataset)
    config = DKLConfig(steps=args.steps, maps_per_step=args.maps_per_step, seed=args.seed)
    models = pretrain_gp_dkl_ensemble(maps, grid, config, args.members, progress=True)
    spreads = [feature_spread(m, maps.height) for m in models]
    out = Path(args.out_dir) / "model.pt"
    out.parent.mkdir(parents=True, exist_ok=True)
    stats = {
        "dataset": args.dataset,
        "train_maps": len(maps.target),
        "steps": args.steps,
        "members": len(models),
        "feature_spread": spreads,
    }
    save_gp_dkl(models, out, stats)
    print(
        f"wrote {out}: {len(models)} member(s), φ's spread over a training map's cells "
        + ", ".join(f"{v:.3f}" for v in spreads)
    )
    saturated = [k for k, v in enumerate(spreads) if v < 0.01]
    if saturated:
        print(
            f"warning: the feature CNN of member(s) {saturated} ended saturated (φ is about one constant, so "
            "the kernel reads the coordinates alone); pretrain again with another --seed or more --maps-per-step"
        )


def cmd_train_gp_att(args: argparse.Namespace) -> None:
    import torch

    from uram_sim.recon.gp_att import ATTConfig, save_gp_att, train_gp_att
    from uram_sim.recon.train import load_maps

    torch.set_num_threads(args.threads)
    maps, grid = load_maps(args.dataset)
    config = ATTConfig(steps=args.steps, objective=args.objective, seed=args.seed)
    model, log = train_gp_att(maps, grid, config, progress=True)
    out = Path(args.out_dir)
    save_gp_att(model, out / "model.pt", {"dataset": args.dataset, "train_maps": len(maps.target), "log": log})
    write_training_log(out, log, step_key="step")
    print(f"wrote {out / 'model.pt'}")


def cmd_train_spectrum_surveying(args: argparse.Namespace) -> None:
    import torch

    from uram_sim.recon.spectrum_surveying import SSConfig, save_spectrum_surveying, train_spectrum_surveying
    from uram_sim.recon.train import TrainConfig, load_maps

    torch.set_num_threads(args.threads)
    maps, grid = load_maps(args.dataset)
    # the reference schedule's proportions: half joint (α = 0.5), a quarter μ only, a quarter σ only
    e = args.epochs
    stages = ((0.5, e // 2), (0.0, e // 4), (1.0, e - e // 2 - e // 4))
    cfg = SSConfig(layers=maps.target.shape[1], loss=args.loss, width=args.width, stages=stages, sampling=args.sampling)
    net, log = train_spectrum_surveying(
        maps,
        grid,
        cfg,
        train_cfg=TrainConfig(**_given(floor_share=args.floor_share)),
        seed=args.seed,
        progress=True,
        out_dir=args.out_dir,
        resume=not args.restart,
        val_fraction=args.val_fraction,
    )
    out = Path(args.out_dir) / "model.pt"
    save_spectrum_surveying(net, out, {"dataset": args.dataset, "train_maps": len(maps.target), "log": log})
    tail = f", validation RMSE {log[-1]['val_rmse']:.4f}" if "val_rmse" in log[-1] else ""
    print(f"wrote {out}{tail}")


def cmd_bench_env(args: argparse.Namespace) -> None:
    from uram_sim.bench.env_speed import env_benchmark_markdown, run_env_benchmark
    from uram_sim.envs.radio_mapping import RadioMappingConfig
    from uram_sim.preflight import check_reconstructor_for_dataset

    check_reconstructor_for_dataset(args.reconstructor, args.dataset)
    cfg = RadioMappingConfig(dataset=args.dataset, split=args.split, reconstructor=args.reconstructor)
    result = run_env_benchmark(cfg, steps=args.steps, threads=args.threads)
    _report(env_benchmark_markdown(result), result, args.json_out)


def cmd_train_policy(args: argparse.Namespace) -> None:
    from uram_sim.envs.radio_mapping import RadioMappingConfig
    from uram_sim.policy.network import PolicyNetConfig
    from uram_sim.policy.train import PPOConfig, train_policy
    from uram_sim.preflight import check_reconstructor_for_dataset

    # else a reconstructor trained for another grid fails in every environment worker at once
    check_reconstructor_for_dataset(args.reconstructor, args.dataset)
    env = RadioMappingConfig(
        dataset=args.dataset,
        split=args.split,
        budget_km=args.budget_km,
        reconstructor=args.reconstructor,
        flight_mode=args.flight_mode,
    )
    cfg = PPOConfig(
        env=env,
        out_dir=args.out_dir,
        total_steps=args.steps,
        n_envs=args.envs,
        eval_every=args.eval_every,
        eval_episodes=args.eval_episodes,
        eval_split=args.eval_split,
        seed=args.seed,
        net=PolicyNetConfig(lookahead=args.lookahead),
        init_from=args.init_from,
    )
    result = train_policy(cfg, resume=not args.restart)
    print(
        f"trained {args.out_dir}: held-out final RMSE {result['eval_rmse']:.4f} ± {result['eval_rmse_std']:.4f}, "
        f"Σ {result['eval_sigma']:.1f}, crashes {100 * result['eval_crash_share']:.0f} %"
    )


def _episode_env(args: argparse.Namespace) -> Any:
    from uram_sim.envs.radio_mapping import RadioMappingConfig

    return RadioMappingConfig(
        dataset=args.dataset,
        split=args.split,
        budget_km=args.budget_km,
        reconstructor=args.reconstructor,
        flight_mode=args.flight_mode,
    )


def cmd_render(args: argparse.Namespace) -> None:
    from uram_sim.viz.render import RenderConfig, render_episode

    cfg = RenderConfig(
        env=_episode_env(args),
        planner=args.planner,
        episode=args.episode,
        seed=args.seed,
        out_dir=args.out_dir,
        video=not args.no_video,
        recording=not args.no_rrd,
    )
    render_episode(cfg)


def cmd_demo(args: argparse.Namespace) -> None:
    from uram_sim.viz.render import RenderConfig, render_episode

    render_episode(RenderConfig(env=_episode_env(args), planner=args.planner, seed=args.seed, out_dir=args.out_dir))


def cmd_bench_closed_loop(args: argparse.Namespace) -> None:
    from uram_sim.bench.closed_loop import ClosedLoopConfig, run_closed_loop
    from uram_sim.envs.radio_mapping import RadioMappingConfig

    cfg = ClosedLoopConfig(
        dataset=args.dataset,
        reconstructors=tuple(args.reconstructors.split(",")),
        planners=tuple(args.planners.split(",")),
        budgets_km=args.budgets_km,
        scenes=args.scenes,
        tx_per_scene=args.tx_per_scene,
        env=RadioMappingConfig(dataset=args.dataset, split="eval", flight_mode=args.flight_mode),
        out_dir=args.out_dir,
        workers=args.workers,
        executor=args.executor,
    )
    summary = run_closed_loop(cfg)
    print((Path(args.out_dir) / "table.md").read_text(encoding="utf-8"))
    print(
        f"{summary['episodes']} episodes ({summary['crashes']} crashes, {summary['over_budget']} over budget); "
        f"reports in {args.out_dir}/"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="uram-sim",
        description="uram-sim: a physics-simulated drone gym for active 3D radio-map reconstruction.",
        epilog="Start with `uram-sim demo` (one closed-loop episode with the shipped policy and UNet); "
        "`uram-sim dataset info uram-150` describes the dataset; `uram-sim VERB --help` tells each verb's flags.",
    )
    verbs = parser.add_subparsers(dest="verb", required=True)

    city = verbs.add_parser("city", help="generate, import, show and measure cities").add_subparsers(
        dest="city_verb", required=True
    )
    gen = city.add_parser("generate", help="generate a procedural OSM-style city")
    gen.add_argument("--style", choices=STYLE_NAMES, default="midrise")
    gen.add_argument("--seed", type=_seed, default=0)
    gen.add_argument("--size-m", type=_positive, default=200.0, help="scene edge length [m]")
    gen.add_argument(
        "--block-size-m",
        type=_positive,
        nargs=2,
        metavar=("LO", "HI"),
        help="block size range [m] (default: the style's)",
    )
    gen.add_argument("--street-width-m", type=float, help="street width [m] (default: the style's)")
    gen.add_argument("--jitter-m", type=float, default=2.0, help="block corner jitter [m]")
    gen.add_argument("--rotation-deg", type=float, help="street grid rotation [deg] (default: from the seed)")
    gen.add_argument("--name", help="city name (default: <style>-<seed>)")
    gen.add_argument("--out", required=True, help="output city .json")
    gen.set_defaults(func=cmd_generate)

    tiling = argparse.ArgumentParser(add_help=False)
    tiling.add_argument("--tile-m", type=_positive, default=200.0, help="tile edge length [m]")
    tiling.add_argument("--stride-m", type=_positive, help="distance between tile origins [m] (default: tile)")
    tiling.add_argument(
        "--min-built-fraction",
        type=_share,
        default=0.05,
        help="drop tiles whose footprints cover less of the tile",
    )

    imp = city.add_parser("import", parents=[tiling], help="import an OSM file or a sionna-rt scene and tile it")
    imp.add_argument("source", help=SOURCE_HELP)
    imp.add_argument("--out-dir", required=True)
    imp.set_defaults(func=cmd_import)

    show = city.add_parser("show", help="top-down PNG: height map, footprints and boxes")
    show.add_argument("city", help=SOURCE_HELP)
    show.add_argument("--png", required=True)
    show.set_defaults(func=cmd_show)

    stats = city.add_parser(
        "stats",
        parents=[tiling],
        help="tile statistics, side by side",
        description="Tile statistics, side by side. The tiling flags cut the sources larger than a tile (OSM "
        "files, sionna-rt scenes, large city files); procedural scenes and folders of tiles are tiles already.",
    )
    stats.add_argument("sources", nargs="+", help=f"{SOURCE_HELP}, or a folder of tiles")
    stats.add_argument("--seeds", type=_count, default=10, help="seeds per procedural:<style> without a seed")
    stats.add_argument("--markdown", help="also write the table to this .md file")
    stats.set_defaults(func=cmd_stats)

    mesh = city.add_parser("mesh", help="export one closed mesh per building plus the ground")
    mesh.add_argument("city", help=SOURCE_HELP)
    mesh.add_argument("--out", required=True, help="folder (ply) or file (obj, glb)")
    mesh.add_argument("--format", choices=MESH_FORMATS, default="ply")
    mesh.add_argument("--geometry", choices=("boxes", "footprint"), default="boxes")
    mesh.set_defaults(func=cmd_mesh)

    fly = verbs.add_parser("fly", help="fly the quadrotor through waypoints in MuJoCo")
    fly.add_argument("--city", required=True, help=SOURCE_HELP)
    fly.add_argument("--waypoints", required=True, help='"x,y,z;x,y,z;..." in metres')
    fly.add_argument("--start", help="x,y,z start [m] (default: the first waypoint)")
    fly.add_argument("--speed-mps", type=_positive, default=10.0, help="cruise speed [m/s]")
    fly.add_argument("--camera-backend", choices=("auto", "gl", "raycast"), default="auto")
    fly.add_argument("--camera-rate-hz", type=_positive, default=5.0, help="depth frames per simulated second")
    fly.add_argument("--trajectory-out", help="CSV t,x,y,z,vx,vy,vz,qw,qx,qy,qz")
    fly.add_argument("--summary-out", help="JSON: outcome, distance, sim and wall time")
    fly.add_argument("--video", help="MP4 of the chase view with the depth image inset")
    fly.set_defaults(func=cmd_fly)

    bench = verbs.add_parser("bench", help="benchmarks").add_subparsers(dest="bench_verb", required=True)
    bsim = bench.add_parser("sim", help="flight-loop speed against raw mj_step, depth frames/s per backend")
    bsim.add_argument("--city", default="procedural:downtown:0", help=SOURCE_HELP)
    bsim.add_argument("--laps", type=_count, default=2, help="laps of the survey square per measurement")
    bsim.add_argument("--repeats", type=_count, default=3, help="repeats per measurement (the fastest is kept)")
    bsim.add_argument("--json-out")
    bsim.add_argument("--markdown-out")
    bsim.set_defaults(func=cmd_bench_sim)

    brad = bench.add_parser(
        "radio", help="dataset builder against raw RadioMapSolver calls; 1 vs 25 tx per call, speed and noise"
    )
    brad.add_argument("--city", default="procedural:midrise:0", help=SOURCE_HELP)
    brad.add_argument("--samples", type=_positive, default=1e6, help="rays per transmitter")
    brad.add_argument("--tx", type=_count, default=25, help="transmitters")
    brad.add_argument("--json-out")
    brad.set_defaults(func=cmd_bench_radio)

    brec = bench.add_parser("recon", help="offline reconstruction benchmark on the test split")
    brec.add_argument("--dataset", default="uram-150")
    brec.add_argument("--reconstructors", default="bayes_unet,gp,idw", help="comma-separated registered names")
    brec.add_argument("--max-maps", type=_count, help="use at most this many test fields")
    brec.add_argument("--iid", type=_numbers, help="i.i.d. sampling shares (default 0.005,0.01,0.02,0.05)")
    brec.add_argument("--flight-km", type=_numbers, help="flight-mask lengths [km] (default 1,2,4)")
    brec.add_argument("--geometry", type=_numbers, help="visible shares of the height map (default 0,0.5,1)")
    brec.add_argument(
        "--floor-db",
        type=float,
        help="censor the samples at this path gain [dB], as the closed loop's scanner does (-120); default: no floor",
    )
    brec.add_argument("--seed", type=_seed, default=0)
    brec.add_argument(
        "--latency-repeats",
        type=_count,
        default=1,
        help="timed calls per field and setting; the latency is their median (the scores stay those of one call)",
    )
    brec.add_argument(
        "--out-dir",
        default="bench-recon",
        help="reports, and fields.jsonl with each finished field: a rerun with the same settings continues it",
    )
    brec.set_defaults(func=cmd_bench_recon)

    benv = bench.add_parser("env", help="decision steps/s per flight mode and where the time goes")
    benv.add_argument("--dataset", default="uram-150")
    benv.add_argument("--split", default="rl")
    benv.add_argument("--reconstructor", default="bayes_unet")
    benv.add_argument("--steps", type=_count, default=40)
    benv.add_argument("--threads", type=_count, default=1, help="torch threads (1: the one-core figure)")
    benv.add_argument("--json-out")
    benv.set_defaults(func=cmd_bench_env)

    dataset = verbs.add_parser("dataset", help="build, describe and check radio-map datasets").add_subparsers(
        dest="dataset_verb", required=True
    )
    dbuild = dataset.add_parser("build", help="plan and trace a dataset (resumable)")
    dbuild.add_argument(
        "--name",
        default="uram-150",
        help="the dataset to plan or continue: uram-150 (the paper's layout), fixture (tiny, for tests), "
        "or a name of your own with --layout",
    )
    dbuild.add_argument(
        "--layout",
        choices=DATASET_LAYOUTS,
        help="scenes, splits and ray budgets of a new dataset (default: the layout --name names)",
    )
    dbuild.add_argument("--out-dir", help="folder (default: assets/datasets/<name>)")
    dbuild.add_argument(
        "--tx-per-scene",
        type=_count,
        help="transmitters per scene in the splits built (paper: 25); a larger count extends a built dataset",
    )
    dbuild.add_argument("--samples", type=_positive, help="rays per transmitter in every split (paper scale: 1e8)")
    dbuild.add_argument(
        "--tx-per-call",
        type=_count,
        help="transmitters of a scene traced together in one Sionna call (default: the layout's, 5). 1 samples "
        "diffraction better in the same time, since a call spreads its diffraction samples over the wedges all "
        "its transmitters light (uram-150's card measures it); a new dataset only",
    )
    dbuild.add_argument("--workers", type=_count, default=1, help="scenes in parallel")
    dbuild.add_argument(
        "--drjit-threads",
        type=_count,
        help="threads each worker's ray tracer runs on (default: the cores shared among local workers, all for "
        "one, 1 for a Ray task, which Ray gives one CPU). 1 builds every field the same bit for bit from the plan; "
        "--workers 2 on 2 cores gives 1, at about the speed of one worker on both",
    )
    dbuild.add_argument("--executor", choices=("local", "ray"), default="local")
    dbuild.add_argument("--splits", default="train,rl,eval", help="which splits to build now")
    dbuild.add_argument("--max-scenes", type=_count, help="stop after this many scenes")
    dbuild.add_argument(
        "--retrace",
        help="scene ids (comma-separated) whose transmitters are placed again and traced again, "
        "as `dataset verify` asks for when one sits inside a building",
    )
    dbuild.set_defaults(func=cmd_dataset_build)
    dinfo = dataset.add_parser("info", help="counts, split and convergence of a dataset")
    dinfo.add_argument("name")
    dinfo.set_defaults(func=cmd_dataset_info)
    dver = dataset.add_parser("verify", help="checksums, counts, no NaN, value ranges")
    dver.add_argument("name")
    dver.add_argument("--partial", action="store_true", help="accept a dataset whose build is not finished")
    dver.set_defaults(func=cmd_dataset_verify)

    train = verbs.add_parser("train", help="train learned components").add_subparsers(dest="train_verb", required=True)
    trec = train.add_parser("recon", help="train the Bayesian UNet (paper Algorithm 1); resumes")
    trec.add_argument("--dataset", default="uram-150")
    trec.add_argument("--out-dir", default="agents/bayes_unet")
    trec.add_argument("--epochs", type=_count, default=150)
    trec.add_argument("--batch-size", type=_count, default=64)
    trec.add_argument("--lr", type=_positive, default=1e-3)
    trec.add_argument("--width", type=_count, default=16, help="channels of the first UNet stage")
    trec.add_argument(
        "--multipliers",
        type=_multipliers,
        help="channel multipliers of the stem and the four encoder stages (default: 1,1,2,8,8)",
    )
    trec.add_argument("--trajectory-mask-prob", type=_share, default=0.5, help="share of flight-shaped radio masks")
    trec.add_argument(
        "--iid-keep-min",
        type=_positive_share,
        default=None,
        help="i.i.d. masks observe a share drawn log-uniformly from this to the curriculum's rate "
        "(default: the curriculum's rate, as in the paper)",
    )
    trec.add_argument("--nll-beta", type=_share, default=0.5, help="β of the β-NLL (0: the paper's plain NLL)")
    trec.add_argument("--no-augment", action="store_true", help="no random rotations / mirrors of the maps")
    trec.add_argument(
        "--no-fill", action="store_true", help="no normalised-convolution front end (the paper's plain inputs)"
    )
    trec.add_argument(
        "--free-space",
        action="store_true",
        help="locate the transmitter from the samples and feed its free-space gain and line of sight to the network",
    )
    trec.add_argument(
        "--convs-per-stage", type=_count, default=1, help="3 × 3 convolutions per UNet stage (the paper: 1)"
    )
    trec.add_argument(
        "--floor-share",
        type=_share,
        help="share of the maps whose samples are censored at the scanner's -120 dB floor, as in closed loop "
        "(default 0.5; 0: none)",
    )
    trec.add_argument(
        "--train-scenes",
        type=_count,
        help="train on this many of the training scenes, drawn by the seed (default: all; validation is unchanged)",
    )
    trec.add_argument("--threads", type=_count, default=2, help="torch CPU threads")
    trec.add_argument("--seed", type=_seed, default=0)
    trec.add_argument("--restart", action="store_true", help="ignore an existing checkpoint")
    trec.add_argument(
        "--recalibrate",
        action="store_true",
        help="do not train: fit η of OUT_DIR/model.pt again on its validation scenes and rewrite it",
    )
    trec.set_defaults(func=cmd_train_recon)

    tdkl = train.add_parser("gp-dkl", help="pretrain the GP-DKL feature extractor and kernel on the training maps")
    tdkl.add_argument("--dataset", default="uram-150")
    tdkl.add_argument("--out-dir", default="agents/gp_dkl")
    tdkl.add_argument("--steps", type=_count, default=600)
    tdkl.add_argument("--maps-per-step", type=_count, default=8, help="maps each step's likelihood averages")
    tdkl.add_argument("--seed", type=_seed, default=0, help="member k is pretrained from seed SEED + k")
    tdkl.add_argument("--members", type=_count, default=5, help="deep-kernel GPs in the ensemble, mixed equally")
    tdkl.set_defaults(func=cmd_train_gp_dkl)

    tatt = train.add_parser("gp-att", help="train GP-ATT (an attentive neural process on the samples alone)")
    tatt.add_argument("--dataset", default="uram-150")
    tatt.add_argument("--out-dir", default="agents/gp_att")
    tatt.add_argument("--steps", type=_count, default=5000, help="training steps (ATTConfig.steps)")
    tatt.add_argument(
        "--objective", choices=("ml", "elbo"), default="ml", help="the predictive's likelihood or the ELBO (ATTConfig)"
    )
    tatt.add_argument("--threads", type=_count, default=2)
    tatt.add_argument("--seed", type=_seed, default=0)
    tatt.set_defaults(func=cmd_train_gp_att)

    tss = train.add_parser("spectrum-surveying", help="train the Spectrum Surveying baseline on the training maps")
    tss.add_argument("--dataset", default="uram-150")
    tss.add_argument("--out-dir", default="agents/spectrum_surveying")
    tss.add_argument("--loss", choices=("reference", "nll"), default="reference")
    tss.add_argument("--width", type=_count, default=24)
    tss.add_argument("--epochs", type=_count, default=40, help="in the reference proportions: ½ joint, ¼ μ, ¼ σ")
    tss.add_argument("--threads", type=_count, default=2, help="torch CPU threads")
    tss.add_argument("--seed", type=_seed, default=0)
    tss.add_argument("--val-fraction", type=_share, default=0.1, help="share of the scenes held out for validation")
    tss.add_argument(
        "--floor-share",
        type=_share,
        help="share of the maps censored at the scanner's -120 dB floor (default: the UNet's, 0.5; 0: none)",
    )
    tss.add_argument(
        "--sampling",
        choices=("per_batch", "curriculum"),
        default="per_batch",
        help="share of observed cells: drawn for each minibatch over the UNet's range, or the UNet's curriculum",
    )
    tss.add_argument("--restart", action="store_true", help="ignore an existing checkpoint")
    tss.set_defaults(func=cmd_train_spectrum_surveying)

    tpol = train.add_parser("policy", help="PPO training of the transformer policy on the RL subset; resumes")
    tpol.add_argument("--dataset", default="uram-150")
    tpol.add_argument("--reconstructor", default="bayes_unet")
    tpol.add_argument("--budget-km", type=_positive, default=1.0)
    tpol.add_argument("--flight-mode", choices=("mujoco", "kinematic"), default="mujoco")
    tpol.add_argument("--steps", type=_count, default=200_000)
    tpol.add_argument("--envs", type=_count, default=2)
    tpol.add_argument("--eval-every", type=_count, default=10_000)
    tpol.add_argument("--eval-episodes", type=_count, default=10)
    tpol.add_argument(
        "--split",
        choices=("rl", "train"),
        default="rl",
        help="scenes the training episodes are drawn from: rl (the paper's RL subset, 10 scenes) or train "
        "(its 105 scenes: the reconstructors' training and validation scenes); never the evaluation scenes "
        "the benchmark scores on",
    )
    tpol.add_argument("--eval-split", default="eval", help="split of the held-out evaluation episodes")
    tpol.add_argument(
        "--lookahead",
        type=_numbers,
        default=(),
        help="distances past each candidate, as fractions of the area (e.g. 0,0.1,0.2,0.35,0.5), where its "
        "token reads the smoothed uncertainty map (default: none, the paper's network)",
    )
    tpol.add_argument("--init-from", help="a trained policy's model.zip whose weights seed a fresh run")
    tpol.add_argument("--out-dir", default="agents/ppo_transformer")
    tpol.add_argument("--seed", type=_seed, default=0)
    tpol.add_argument("--restart", action="store_true")
    tpol.set_defaults(func=cmd_train_policy)

    def episode_args(p: argparse.ArgumentParser, planner: str, reconstructor: str, dataset: str) -> None:
        p.add_argument("--dataset", default=dataset)
        p.add_argument("--planner", default=planner, help="registered planner (ppo = the trained policy)")
        p.add_argument("--reconstructor", default=reconstructor, help="registered reconstructor")
        p.add_argument("--budget-km", type=_positive, default=1.0)
        p.add_argument("--flight-mode", choices=("mujoco", "kinematic"), default="mujoco")
        p.add_argument("--seed", type=_seed, default=0, help="episode seed when the split has no fixed episodes")
        p.add_argument("--split", default="eval", help="eval (the fixed closed-loop episodes), rl or train (drawn)")

    render = verbs.add_parser("render", help="fly one closed-loop episode to an MP4, a Rerun .rrd and a summary")
    episode_args(render, "ppo", "bayes_unet", "uram-150")
    render.add_argument("--episode", help="closed-loop episode id of the manifest (default: the first)")
    render.add_argument("--out-dir", default="render-output")
    render.add_argument("--no-video", action="store_true")
    render.add_argument("--no-rrd", action="store_true")
    render.set_defaults(func=cmd_render)

    demo = verbs.add_parser(
        "demo", help="one closed-loop episode with the trained policy and the Bayesian UNet (MP4, .rrd, summary)"
    )
    episode_args(demo, "ppo", "bayes_unet", "uram-150")
    demo.add_argument("--out-dir", default="demo-output")
    demo.set_defaults(func=cmd_demo)

    bcl = bench.add_parser("closed-loop", help="reconstructors × planners × budgets on the test episodes (resumable)")
    bcl.add_argument("--dataset", default="uram-150")
    bcl.add_argument("--reconstructors", default="bayes_unet,spectrum_surveying,gp_dkl")
    bcl.add_argument("--planners", default="ppo,cmaes,mcts,random,greedy", help="the first is the paired reference")
    bcl.add_argument("--budgets-km", type=_numbers, default=(1.0, 2.0, 4.0), help="travel budgets [km]")
    bcl.add_argument(
        "--scenes",
        type=_count,
        help="use the first N evaluation scenes, or all where the dataset has fewer (default: all)",
    )
    bcl.add_argument(
        "--tx-per-scene",
        type=_count,
        help="the first K episodes of each scene, or all it has where fewer (default: all; uram-150 has 5)",
    )
    bcl.add_argument("--flight-mode", choices=("mujoco", "kinematic"), default="mujoco")
    bcl.add_argument("--workers", type=_count, default=2)
    bcl.add_argument("--executor", choices=("local", "ray"), default="local")
    bcl.add_argument("--out-dir", default="bench-closed-loop")
    bcl.set_defaults(func=cmd_bench_closed_loop)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 2 bad input)."""
    args = build_parser().parse_args(argv)
    try:
        # bad names and unwritable paths are found before any work, not after an episode, a
        # training run or the loading of a dataset's maps
        _check_parts(args)
        if isinstance(getattr(args, "dataset", None), str):
            _dataset_folder(args.dataset, "--dataset")
        _check_outputs(args)
        args.func(args)
    except (CityError, UsageError, ValueError, RuntimeError) as err:
        print(f"uram-sim: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        where = f"{err.filename}: {err.strerror}" if err.filename and err.strerror else str(err)
        print(f"uram-sim: error: {where}", file=sys.stderr)
        return 2
    return 0


# the flags that name registered parts, and the flags that name files or folders written
_PART_FLAGS = ("reconstructor", "reconstructors", "planner", "planners")
_OUTPUT_FOLDER_FLAGS = ("out_dir",)
_OUTPUT_FILE_FLAGS = ("out", "json_out", "markdown_out", "summary_out", "trajectory_out", "video", "png", "markdown")


def _flag(attr: str) -> str:
    return "--" + attr.replace("_", "-")


def _built_datasets() -> str:
    """The names of the datasets under ``assets/datasets``, for messages."""
    from uram_sim.radio.dataset import DATASETS_DIR

    return ", ".join(sorted(p.parent.name for p in DATASETS_DIR.glob("*/manifest.json"))) or "none"


def _dataset_folder(value: str, flag: str) -> Path:
    """The folder of the built dataset that ``flag`` names (a name under ``assets/datasets``
    or a folder), or a message that says how to build it."""
    from uram_sim.radio.dataset import dataset_dir

    folder = dataset_dir(value)
    if (folder / "manifest.json").is_file():
        return folder
    if folder.name != value:
        build = f"--out-dir {value}"
    else:
        build = f"--name {value}" + ("" if value in DATASET_LAYOUTS else " --layout uram-150")
    raise UsageError(
        f"{flag} {value!r}: no dataset at {folder} (no manifest.json); built: {_built_datasets()}. "
        f"Check the name, or plan and trace one with `uram-sim dataset build {build}`"
    )


def _check_parts(args: argparse.Namespace) -> None:
    """Every part a flag names is registered, and the weights file it would load exists."""
    from uram_sim.planning.planners import PLANNERS
    from uram_sim.recon.registry import RECONSTRUCTORS

    for attr in _PART_FLAGS:
        value = getattr(args, attr, None)
        if not isinstance(value, str):
            continue
        registry = PLANNERS if attr.startswith("planner") else RECONSTRUCTORS
        for spec in value.split(","):
            try:
                weights = registry.weights_file(spec)
            except KeyError as err:
                raise UsageError(f"{_flag(attr)} {spec!r}: {err.args[0]}") from None
            if weights is not None and not weights.is_file():
                raise UsageError(
                    f"{_flag(attr)} {spec!r}: its weights file {weights} does not exist; train it first "
                    "(`uram-sim train ...`, see the README) or name an existing one after '@'"
                )
            if "@" in spec:  # a file the user names; the shipped defaults are known to load
                _check_loads(registry, spec, weights, _flag(attr))


def _check_loads(registry: Any, spec: str, weights: Path, flag: str) -> None:
    """The part loads from its weights file: a torn, empty or foreign file (another part's
    weights) is named here, not in a traceback from inside torch or pickle."""
    import pickle
    import zipfile

    from uram_sim.fileio import UnreadableFileError

    try:
        registry.make(spec)
    except UnreadableFileError as err:  # its message names the file and the fix already
        raise UsageError(f"{flag} {spec!r}: {err}") from None
    except (pickle.UnpicklingError, EOFError, KeyError, ValueError, zipfile.BadZipFile) as err:
        name = spec.partition("@")[0]
        raise UsageError(
            f"{flag} {spec!r}: {weights} is not a {name} {registry.kind}'s weights ({type(err).__name__}: {err}); "
            f"give a file that training the {name} {registry.kind} wrote (`uram-sim train ...`, see the README)"
        ) from None


def _check_outputs(args: argparse.Namespace) -> None:
    """The folders the command writes into can be made (they are made now, as the command would)."""
    folders = [(a, Path(getattr(args, a))) for a in _OUTPUT_FOLDER_FLAGS if getattr(args, a, None)]
    folders += [(a, Path(getattr(args, a)).parent) for a in _OUTPUT_FILE_FLAGS if getattr(args, a, None)]
    for attr, folder in folders:
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise UsageError(
                f"{_flag(attr)} {getattr(args, attr)}: cannot make the folder {folder} ({err.strerror or err}); "
                "pick a writable place"
            ) from None


if __name__ == "__main__":
    sys.exit(main())
