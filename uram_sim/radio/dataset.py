"""Radio-map datasets: the plan (scenes, split, transmitters, episodes), the resumable
builder, and the checks.

A dataset is a folder::

    manifest.json        scenes, split, transmitters, closed-loop episodes, shard checksums
    cities/<scene>.json  the scene's city file
    fields/<scene>.npz   the scene's radio shard (all its transmitters, see uram_sim.radio.field)
    card.md              the dataset card

The manifest is rewritten atomically after every finished shard, so an interrupted build
continues where it stopped; a shard whose checksum does not match is rebuilt.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from shapely.geometry import Point, box
from tqdm import tqdm

from uram_sim.city.cityfile import load_city, save_city
from uram_sim.city.cuboids import ground_taken
from uram_sim.city.grid import GridSpec
from uram_sim.city.model import City
from uram_sim.city.procedural import ProceduralCityConfig, generate_city
from uram_sim.city.sionna_scenes import import_sionna_scene
from uram_sim.city.tiling import tile_city
from uram_sim.fileio import atomic_write_text
from uram_sim.parallel import run_tasks
from uram_sim.radio.field import FieldFileError, SceneFields, _grid_doc, grid_from_doc, load_shard, save_shard
from uram_sim.radio.sionna_backend import RadioConfig, SionnaTracer
from uram_sim.radio.transmitters import TransmitterConfig, place_transmitters, transmitters_inside_buildings

MANIFEST_FORMAT = "uram-sim.dataset"
MANIFEST_VERSION = 1
DATASETS_DIR = Path(__file__).resolve().parents[2] / "assets" / "datasets"
SPLITS = ("train", "rl", "eval")


class DatasetError(ValueError):
    """A dataset is missing, inconsistent or fails verification; the message says what and how to fix it."""


@dataclass(frozen=True)
class Quality:
    """Ray budget of one split: ``samples_per_tx`` rays split into ``runs`` independent runs."""

    tx_per_scene: int
    samples_per_tx: int
    runs: int


@dataclass(frozen=True)
class DatasetConfig:
    """What a dataset contains.

    Attributes:
        name: Dataset name (its folder under ``assets/datasets``).
        seed: Seed of every choice (scenes, split, transmitters, episodes).
        real_sources: sionna-rt city scenes tiled into real scenes.
        real_scenes: How many real tiles to use (at most what the sources give).
        procedural_styles: Styles of the procedural scenes.
        total_scenes: Scenes in all.
        test_fraction: Fraction of scenes in the test split (stratified by source).
        rl_scenes: Test scenes set aside for training the Stage II policy (paper: 10).
        quality: Ray budget per split (``train`` scenes, the ``rl`` subset, ``eval`` scenes).
        eval_episode_tx: Transmitters per evaluation scene in the closed-loop episode list.
        grid: The grid of every field.
        radio: Ray-tracing settings other than the budget.
        tile_m: Scene size [m].
    """

    name: str = "uram-150"
    seed: int = 150
    real_sources: tuple[str, ...] = ("munich", "florence", "etoile", "san_francisco")
    real_scenes: int = 80
    procedural_styles: tuple[str, ...] = ("downtown", "midrise", "residential", "industrial", "mixed")
    total_scenes: int = 150
    test_fraction: float = 0.3
    rl_scenes: int = 10
    quality: dict[str, Quality] = field(
        default_factory=lambda: {
            "train": Quality(10, 10_000_000, 2),
            "rl": Quality(10, 10_000_000, 2),
            "eval": Quality(5, 40_000_000, 4),
        }
    )
    eval_episode_tx: int = 5
    grid: GridSpec = field(default_factory=GridSpec)
    radio: RadioConfig = field(default_factory=RadioConfig)
    tile_m: float = 200.0


def fixture_config() -> DatasetConfig:
    """A tiny dataset built by the same code, for tests: 4 small scenes, 2 transmitters each."""
    small = Quality(2, 200_000, 2)
    return DatasetConfig(
        name="fixture",
        seed=7,
        real_sources=("etoile",),
        real_scenes=2,
        procedural_styles=("midrise",),
        total_scenes=4,
        test_fraction=0.5,
        rl_scenes=1,
        quality={"train": small, "rl": small, "eval": small},
        eval_episode_tx=2,
        grid=GridSpec(cell_m=8.0, shape=(25, 25), layer_heights_m=(10.0, 30.0)),
    )


# --- the plan -------------------------------------------------------------------------


def _real_tiles(cfg: DatasetConfig) -> list[City]:
    tiles = []
    for name in cfg.real_sources:
        city, _ = import_sionna_scene(name)
        tiles.extend(tile_city(city).tiles)
    return tiles


def _stratified_pick(groups: dict[str, list[Any]], count: int, rng: np.random.Generator) -> list[Any]:
    """``count`` items from the groups in proportion to their sizes (largest remainder)."""
    total = sum(len(v) for v in groups.values())
    count = min(count, total)
    quotas = {k: count * len(v) / total for k, v in groups.items()}
    take = {k: math.floor(q) for k, q in quotas.items()}
    for k in sorted(quotas, key=lambda k: quotas[k] - take[k], reverse=True)[: count - sum(take.values())]:
        take[k] += 1
    out = []
    for k in sorted(groups):
        items = list(groups[k])
        order = rng.permutation(len(items))
        out.extend(items[i] for i in sorted(order[: take[k]]))
    return out


def _split(sources: list[str], cfg: DatasetConfig, rng: np.random.Generator) -> list[str]:
    """Split labels per scene: test scenes stratified by source, then the RL subset among them."""
    by_source: dict[str, list[int]] = defaultdict(list)
    for i, s in enumerate(sources):
        by_source[s].append(i)
    test = set(_stratified_pick(by_source, round(cfg.test_fraction * len(sources)), rng))
    test_by_source = {k: [i for i in v if i in test] for k, v in by_source.items()}
    test_by_source = {k: v for k, v in test_by_source.items() if v}
    rl = set(_stratified_pick(test_by_source, cfg.rl_scenes, rng))
    return ["train" if i not in test else "rl" if i in rl else "eval" for i in range(len(sources))]


def start_position(
    city: City, seed: int, altitude_m: float = 20.0, clearance_m: float = 5.0, edge_m: float = 20.0
) -> tuple[float, float, float]:
    """A free start at ``altitude_m`` above open ground: at least ``clearance_m`` from every
    building, its footprint and its cuboid boxes (so the first depth frame sees the street
    around the drone, not one roof), and ``edge_m`` inside the scene."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x57A7]))
    x0, y0, x1, y1 = city.extent_m
    region = box(x0 + edge_m, y0 + edge_m, x1 - edge_m, y1 - edge_m)
    near = [g.buffer(clearance_m) for g in ground_taken(city)]
    for _ in range(10_000):
        p = Point(rng.uniform(region.bounds[0], region.bounds[2]), rng.uniform(region.bounds[1], region.bounds[3]))
        if not any(f.contains(p) for f in near):
            return (round(p.x, 3), round(p.y, 3), float(altitude_m))
    raise RuntimeError(f"city {city.name!r}: no open ground for a start position")


def plan_dataset(cfg: DatasetConfig, folder: Path, progress: Callable[[str], None] = print) -> dict[str, Any]:
    """Choose the scenes, write their city files, and return a new manifest (nothing traced yet)."""
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 0x0DA7]))
    progress(f"planning {cfg.name}: importing {', '.join(cfg.real_sources)} and generating procedural scenes")
    real = _real_tiles(cfg) if cfg.real_scenes > 0 else []
    by_city: dict[str, list[City]] = defaultdict(list)
    for t in real:
        by_city[t.source].append(t)
    chosen_real = _stratified_pick(by_city, cfg.real_scenes, rng)
    n_proc = cfg.total_scenes - len(chosen_real)
    procedural = []
    for i in range(n_proc):
        style = cfg.procedural_styles[i % len(cfg.procedural_styles)]
        seed = int(rng.integers(0, 2**31 - 1))
        procedural.append(generate_city(ProceduralCityConfig(style=style, seed=seed, size_m=(cfg.tile_m, cfg.tile_m))))
    cities = chosen_real + procedural
    sources = [c.source.split(" ")[0] for c in cities]
    splits = _split(sources, cfg, rng)
    scenes = []
    for i, (city, split) in enumerate(zip(cities, splits, strict=True)):
        sid = f"s{i:03d}"
        scene_seed = int(rng.integers(0, 2**31 - 1))
        save_city(city, folder / "cities" / f"{sid}.json")
        txs = place_transmitters(city, scene_seed, cfg.grid.layer_heights_m, TransmitterConfig())
        q = cfg.quality[split]
        scenes.append(
            {
                "id": sid,
                "name": city.name,
                "source": sources[i],
                "split": split,
                "seed": scene_seed,
                "city": f"cities/{sid}.json",
                "transmitters": [{"position_m": list(t.position_m), "kind": t.kind} for t in txs],
                "tx_count": q.tx_per_scene,
                "samples_per_tx": q.samples_per_tx,
                "runs": q.runs,
                "shard": None,
                "sha256": None,
                "tx_done": 0,
            }
        )
    episodes = []
    for s in scenes:
        if s["split"] != "eval":
            continue
        city = load_city(folder / s["city"])
        for k in range(min(cfg.eval_episode_tx, s["tx_count"])):
            ep_seed = int(rng.integers(0, 2**31 - 1))
            episodes.append(
                {
                    "id": f"e{len(episodes):03d}",
                    "scene": s["id"],
                    "tx": k,
                    "start_m": list(start_position(city, ep_seed)),
                    "seed": ep_seed,
                }
            )
    config_doc = asdict(cfg)
    config_doc["grid"] = _grid_doc(cfg.grid)
    return {
        "format": MANIFEST_FORMAT,
        "version": MANIFEST_VERSION,
        "name": cfg.name,
        "created_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "grid": _grid_doc(cfg.grid),
        "config": config_doc,
        "scenes": scenes,
        "episodes": episodes,
    }


# --- manifest I/O ----------------------------------------------------------------------


def dataset_dir(name_or_path: str | os.PathLike[str]) -> Path:
    """A dataset's folder: a path, or a name under ``assets/datasets``."""
    p = Path(name_or_path)
    return p if (p / "manifest.json").is_file() or p.is_absolute() or len(p.parts) > 1 else DATASETS_DIR / p


def load_manifest(folder: str | os.PathLike[str]) -> dict[str, Any]:
    """The manifest of the dataset in ``folder``."""
    path = Path(folder) / "manifest.json"
    if not path.is_file():
        raise DatasetError(
            f"{path.parent}: no dataset here (no manifest.json); build it with "
            f"`uram-sim dataset build --name {path.parent.name}`"
        )
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise DatasetError(f"{path}: corrupt manifest ({err.msg} at line {err.lineno})") from None
    if doc.get("format") != MANIFEST_FORMAT or doc.get("version") != MANIFEST_VERSION:
        raise DatasetError(f"{path}: not a version-{MANIFEST_VERSION} uram-sim dataset manifest")
    return doc


def save_manifest(folder: Path, manifest: dict[str, Any]) -> None:
    atomic_write_text(folder / "manifest.json", json.dumps(manifest, indent=1, sort_keys=False) + "\n")


def manifest_config(manifest: dict[str, Any]) -> DatasetConfig:
    """The :class:`DatasetConfig` a manifest was planned with."""
    doc = dict(manifest["config"])
    doc["grid"] = grid_from_doc(doc["grid"])
    doc["radio"] = RadioConfig(**doc["radio"])
    doc["quality"] = {k: Quality(**v) for k, v in doc["quality"].items()}
    for key in ("real_sources", "procedural_styles"):
        doc[key] = tuple(doc[key])
    return DatasetConfig(**doc)


# --- building --------------------------------------------------------------------------

_TRACER: SionnaTracer | None = None


def _tracer(radio: RadioConfig, threads: int | None) -> SionnaTracer:
    global _TRACER  # one tracer per worker process keeps Sionna's kernels warm across scenes
    if _TRACER is None or _TRACER.config != radio or _TRACER.threads != threads:
        _TRACER = SionnaTracer(radio, threads)
    return _TRACER


def threads_per_worker(workers: int, executor: str, cores: int | None = None) -> int | None:
    """Dr.Jit threads for each of ``workers`` local processes: the cores shared among them, so
    that they do not oversubscribe the machine (``None``, Dr.Jit's every core, for one worker).
    A Ray task gets 1: Ray reserves one CPU for each task and runs as many side by side."""
    if executor == "ray":
        return 1
    if workers == 1:
        return None
    if cores is None:
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
    return max(1, cores // workers)


def build_scene_shard(
    folder: str,
    scene: dict[str, Any],
    grid_doc: dict[str, Any],
    radio_doc: dict[str, Any],
    drjit_threads: int | None = None,
) -> dict[str, Any]:
    """Trace one scene's missing transmitters on ``drjit_threads`` (see :class:`SionnaTracer`)
    and write its shard (runs in a worker)."""
    root = Path(folder)
    grid = grid_from_doc(grid_doc)
    radio = replace(RadioConfig(**radio_doc), samples_per_tx=scene["samples_per_tx"], runs=scene["runs"])
    city = load_city(root / scene["city"])
    have: SceneFields | None = None
    if scene.get("shard") and scene.get("tx_done", 0) > 0:
        try:
            have = load_shard(root / scene["shard"], scene["sha256"])
        except FieldFileError:
            have = None
    done = have.num_tx if have is not None else 0
    todo = scene["tx_count"] - done
    positions = np.array([t["position_m"] for t in scene["transmitters"][: scene["tx_count"]]], dtype=float)
    kinds = tuple(t["kind"] for t in scene["transmitters"][: scene["tx_count"]])
    t0 = time.perf_counter()
    result = _tracer(radio, drjit_threads).trace(city, positions[done:], grid, seed=scene["seed"] + 1000 * done)
    gain = result.gain_db if have is None else np.concatenate([have.gain_db, result.gain_db])
    conv = (
        result.convergence
        if have is None
        else {k: have.convergence.get(k, []) + v for k, v in result.convergence.items()}
    )

    def by_tx(key: str, value: Any) -> list[Any]:
        # an extended shard's parts were traced apart, and the trace's own metadata holds only
        # the latest part's value (None for a part from before the key was recorded)
        earlier = have.metadata.get(f"{key}_by_tx", [None] * done) if have is not None else []
        return [*earlier, *[value] * todo]

    meta = result.metadata | {
        "city": scene["name"],
        "source": scene["source"],
        "seed_by_tx": by_tx("seed", int(result.metadata["seed"])),
        "drjit_threads_by_tx": by_tx("drjit_threads", result.metadata["drjit_threads"]),  # bit for bit where 1
    }
    fields = SceneFields(scene["id"], grid, gain, positions, kinds, conv, meta)
    shard = f"fields/{scene['id']}.npz"
    sha = save_shard(fields, root / shard)
    return {
        "id": scene["id"],
        "shard": shard,
        "sha256": sha,
        "tx_done": fields.num_tx,
        "traced_tx": todo,
        "build_seconds": round(time.perf_counter() - t0, 2),
        "solver_seconds": round(result.solver_seconds, 2),
        "convergence": conv,
    }


def _pending(manifest: dict[str, Any], folder: Path, splits: Iterable[str]) -> list[dict[str, Any]]:
    out = []
    wanted = set(splits)
    for s in manifest["scenes"]:
        if s["split"] not in wanted:
            continue
        ok = s.get("sha256") and (folder / s["shard"]).is_file() and s["tx_done"] >= s["tx_count"]
        if ok:
            continue
        out.append(s)
    order = {k: i for i, k in enumerate(SPLITS)}
    return sorted(out, key=lambda s: (order[s["split"]], s["id"]))


def build_dataset(
    cfg: DatasetConfig,
    folder: Path | None = None,
    workers: int = 1,
    executor: str = "local",
    splits: Iterable[str] = SPLITS,
    max_scenes: int | None = None,
    progress: Callable[[str], None] = tqdm.write,
    show_bar: bool = True,
    retrace: Iterable[str] = (),
    drjit_threads: int | None = None,
) -> dict[str, Any]:
    """Plan (if new) and build a dataset, resuming a partial one.

    Args:
        cfg: What the dataset contains (ignored but for ``quality.tx_per_scene`` if the
            dataset is already planned: a larger count extends the scenes of ``splits``).
        folder: Where; default ``assets/datasets/<name>``.
        workers: Scenes traced in parallel (local processes, or Ray tasks).
        executor: ``"local"`` (process pool) or ``"ray"``.
        splits: Which splits to build now (train scenes first, then the RL subset, then eval).
        max_scenes: Stop after this many shards (for incremental builds).
        progress: Where progress lines go.
        show_bar: Show a progress bar with the ETA (on stderr).
        retrace: Scenes (ids) whose transmitters are placed again from their scene seed, as
            :func:`place_transmitters` places them now, and traced again, whatever their split
            (what :func:`verify_dataset` asks for when a transmitter sits inside a building).
        drjit_threads: Dr.Jit threads each worker traces on (default:
            :func:`threads_per_worker`). 1 makes every field the same bit for bit when built
            again from the plan (see :class:`SionnaTracer`); with as many local workers as
            cores it costs about nothing (``scripts/radio_reproducibility.py``).

    Returns:
        The manifest.
    """
    if drjit_threads is not None and drjit_threads < 1:
        raise ValueError(f"drjit_threads must be at least 1, got {drjit_threads}")
    folder = folder or DATASETS_DIR / cfg.name
    folder.mkdir(parents=True, exist_ok=True)
    splits = tuple(splits)
    unknown = sorted(set(splits) - set(SPLITS))
    if unknown:
        raise DatasetError(f"splits {unknown} do not exist; pick from {list(SPLITS)}")
    if (folder / "manifest.json").is_file():
        manifest = load_manifest(folder)
        for s in manifest["scenes"]:  # a larger build extends a smaller one, in the splits built now
            if s["split"] not in splits:
                continue
            want = cfg.quality[s["split"]].tx_per_scene
            if want > s["tx_count"]:
                s["tx_count"] = min(want, len(s["transmitters"]))
    else:
        manifest = plan_dataset(cfg, folder, progress)
        save_manifest(folder, manifest)
    retrace = tuple(retrace)
    if retrace:
        _replace_transmitters(manifest, folder, retrace, progress)
        save_manifest(folder, manifest)  # the old shard stays until the new one replaces it
        splits = tuple(dict.fromkeys(splits + tuple(s["split"] for s in manifest["scenes"] if s["id"] in retrace)))
    pending = _pending(manifest, folder, splits)[:max_scenes]
    by_id = {s["id"]: s for s in manifest["scenes"]}
    radio_doc = manifest["config"]["radio"]
    total_tx = sum(s["tx_count"] - s.get("tx_done", 0) for s in pending)
    progress(
        f"{cfg.name}: {len(pending)} scenes to trace ({total_tx} transmitters), "
        f"{len(manifest['scenes']) - len(_pending(manifest, folder, SPLITS))} of {len(manifest['scenes'])} done"
    )
    bar = tqdm(total=total_tx, unit="tx", desc=cfg.name, disable=not show_bar, dynamic_ncols=True)

    def record(result: dict[str, Any]) -> None:
        scene = by_id[result["id"]]
        scene.update({k: v for k, v in result.items() if k != "id"})
        manifest.setdefault("build", {}).setdefault("seconds", 0.0)
        manifest["build"]["seconds"] = round(manifest["build"]["seconds"] + result["build_seconds"], 1)
        save_manifest(folder, manifest)
        write_card(folder, manifest)  # the card follows the build, which may stop at any scene
        bar.update(result["traced_tx"])
        conv = result["convergence"].get("rms_db_half", [])
        bar.set_postfix_str(
            f"{result['id']} {scene['split']} {result['build_seconds']:.0f} s, half-budget RMS "
            f"{np.nanmedian(conv) if conv else float('nan'):.2f} dB"
        )
        progress(
            f"{result['id']} ({scene['split']}, {scene['source']}): {result['traced_tx']} tx in "
            f"{result['build_seconds']:.0f} s"
        )

    threads = drjit_threads if drjit_threads is not None else threads_per_worker(workers, executor)
    tasks = [(str(folder), s, manifest["grid"], radio_doc, threads) for s in pending]
    for result in run_tasks(build_scene_shard, tasks, executor=executor, workers=workers):
        record(result)
    bar.close()
    write_card(folder, manifest)  # also when nothing was left to build
    return manifest


def _replace_transmitters(
    manifest: dict[str, Any], folder: Path, scene_ids: tuple[str, ...], progress: Callable[[str], None]
) -> None:
    """Place the transmitters of ``scene_ids`` again and mark their fields as not traced."""
    by_id = {s["id"]: s for s in manifest["scenes"]}
    unknown = sorted(set(scene_ids) - set(by_id))
    if unknown:
        raise DatasetError(
            f"retrace: {manifest['name']} has no scene {', '.join(unknown)}; see `uram-sim dataset info`"
        )
    heights = tuple(manifest["grid"]["layer_heights_m"])
    for sid in scene_ids:
        scene = by_id[sid]
        city = load_city(folder / scene["city"])
        before = [t["position_m"] for t in scene["transmitters"]]
        txs = place_transmitters(city, scene["seed"], heights, TransmitterConfig(count=len(before)))
        scene["transmitters"] = [{"position_m": list(t.position_m), "kind": t.kind} for t in txs]
        moved = sum(1 for a, t in zip(before, txs, strict=True) if list(a) != list(t.position_m))
        scene.update(sha256=None, tx_done=0, convergence={})
        progress(f"{sid} ({scene['split']}): transmitters placed again ({moved} of {len(txs)} moved); tracing it again")


def card_extra(folder: Path) -> str:
    """The measured sections a dataset folder keeps beside its card (``experiments.md``)."""
    path = folder / "experiments.md"
    return "\n" + path.read_text(encoding="utf-8") if path.is_file() else ""


# --- checks and the card ---------------------------------------------------------------


def verify_dataset(folder: str | os.PathLike[str], require_complete: bool = True) -> list[str]:
    """Check a dataset: checksums, counts, no NaN, value ranges. Returns report lines.

    Raises:
        DatasetError: the first problem found, naming the scene and the fix.
    """
    root = Path(folder)
    manifest = load_manifest(root)
    grid = grid_from_doc(manifest["grid"])
    shape = (len(grid.layer_heights_m), *grid.shape)
    lines, counts = [], defaultdict(int)
    ids = {s["id"] for s in manifest["scenes"]}
    for s in manifest["scenes"]:
        counts[s["split"]] += 1
        if not s.get("sha256"):
            if require_complete:
                raise DatasetError(
                    f"scene {s['id']} has no shard yet; continue the build with "
                    f"`uram-sim dataset build --name {manifest['name']}`"
                )
            continue
        try:
            fields = load_shard(root / s["shard"], s["sha256"])
        except FieldFileError as err:
            raise DatasetError(f"scene {s['id']}: {err}") from None
        city = load_city(root / s["city"])
        if fields.gain_db.shape != (s["tx_done"], *shape):
            raise DatasetError(
                f"scene {s['id']}: fields have shape {fields.gain_db.shape}, expected {(s['tx_done'], *shape)}"
            )
        if require_complete and s["tx_done"] < s["tx_count"]:
            raise DatasetError(f"scene {s['id']}: {s['tx_done']} of {s['tx_count']} transmitters built")
        g = fields.gain_db
        if np.isnan(g).any():
            raise DatasetError(f"scene {s['id']}: NaN in the path gain")
        inside = transmitters_inside_buildings(city, [t["position_m"] for t in s["transmitters"][: s["tx_done"]]])
        if inside:
            which = ", ".join(f"#{k} in {b}" for k, b in inside.items())
            raise DatasetError(
                f"scene {s['id']}: transmitters {which} sit inside a building's cuboid boxes, so their "
                f"fields were traced from within a closed box; place them again and trace the scene "
                f"with `uram-sim dataset build --name {manifest['name']} --retrace {s['id']}`"
            )
        finite = g[np.isfinite(g)]
        if finite.size == 0 or finite.max() > 0.0 or finite.min() < -320.0:
            raise DatasetError(f"scene {s['id']}: path gain outside [-320, 0] dB")
    for e in manifest["episodes"]:
        if e["scene"] not in ids:
            raise DatasetError(f"episode {e['id']} names unknown scene {e['scene']}")
    built = sum(1 for s in manifest["scenes"] if s.get("sha256"))
    lines.append(
        f"{manifest['name']}: {len(manifest['scenes'])} scenes ({', '.join(f'{k} {v}' for k, v in counts.items())}), "
        f"{built} shards verified, {len(manifest['episodes'])} closed-loop episodes"
    )
    return lines


def dataset_summary(manifest: dict[str, Any]) -> dict[str, Any]:
    """Counts and convergence figures per split."""
    out: dict[str, Any] = {}
    for split in SPLITS:
        scenes = [s for s in manifest["scenes"] if s["split"] == split]
        built = [s for s in scenes if s.get("sha256")]
        rms = [v for s in built for v in s.get("convergence", {}).get("rms_db_half", [])]
        flips = [v for s in built for v in s.get("convergence", {}).get("flip_fraction_half", [])]
        out[split] = {
            "scenes": len(scenes),
            "built": len(built),
            "tx": sum(s["tx_done"] for s in built),
            "samples_per_tx": scenes[0]["samples_per_tx"] if scenes else None,
            "runs": scenes[0]["runs"] if scenes else None,
            "sources": dict(
                sorted(
                    defaultdict(
                        int,
                        {k: sum(1 for s in scenes if s["source"] == k) for k in {s["source"] for s in scenes}},
                    ).items()
                )
            ),
            "rms_db_half_median": float(np.median(rms)) if rms else None,
            "rms_db_half_p90": float(np.percentile(rms, 90)) if rms else None,
            "flip_fraction_half_median": float(np.median(flips)) if flips else None,
            "build_seconds": round(sum(s.get("build_seconds", 0.0) for s in built), 1),
        }
    return out


def write_card(folder: Path, manifest: dict[str, Any], extra_sections: str | None = None) -> Path:
    """Write ``card.md`` from the manifest and the folder's ``experiments.md`` (atomically)."""
    extra_sections = card_extra(folder) if extra_sections is None else extra_sections
    cfg = manifest["config"]
    summary = dataset_summary(manifest)
    grid = manifest["grid"]
    radio = cfg["radio"]
    rows = []

    def fmt(v: float | None, spec: str) -> str:
        return "–" if v is None else format(v, spec)

    for split, s in summary.items():
        if not s["scenes"]:
            continue
        rows.append(
            f"| {split} | {s['built']}/{s['scenes']} | {s['tx']} | {s['samples_per_tx']:.0e} ({s['runs']} runs) | "
            f"{fmt(s['rms_db_half_median'], '.2f')} / {fmt(s['rms_db_half_p90'], '.2f')} | "
            f"{fmt(None if s['flip_fraction_half_median'] is None else 100 * s['flip_fraction_half_median'], '.2f')} | "
            f"{s['build_seconds'] / 3600:.2f} |"
        )
    sources = defaultdict(int)
    for sc in manifest["scenes"]:
        sources[sc["source"]] += 1
    text = f"""# Dataset card: {manifest["name"]}

Radio maps ray-traced with Sionna RT over 200 m × 200 m city scenes, for active 3D
radio-map reconstruction (the 3D-URAM setting). Built with `uram-sim dataset build --name
{manifest["name"]}`; checked with `uram-sim dataset verify {manifest["name"]}`.

## Contents
- {len(manifest["scenes"])} scenes: {", ".join(f"{k} {v}" for k, v in sorted(sources.items()))}.
- Grid: {grid["shape"][0]} × {grid["shape"][1]} cells of {grid["cell_m"]} m, layers at
  {", ".join(f"{h:g}" for h in grid["layer_heights_m"])} m. Path gain [dB] per transmitter, stored
  as int16 centi-dB (0.01 dB steps; `-32768` = no ray reached the cell).
- Split by scene, stratified by source: train (Stage I), rl (Stage II policy training,
  {cfg["rl_scenes"]} test scenes), eval (closed-loop evaluation: {len(manifest["episodes"])} fixed
  episodes in `manifest.json`, scene × transmitter × start at 20 m).
- Transmitters: 25 candidates per scene (2 in 5 rooftop on a 3–5 m mast, 3 in 5 at street
  level 2–6 m), reproducible from the scene seed; a build computes the first N.

## Ray tracing
- Sionna RT {radio.get("frequency_hz", 0) / 1e9:g} GHz, isotropic antennas, {radio["tx_power_dbm"]} dBm,
  max depth {radio["max_depth"]}, specular reflection, diffraction {"on" if radio["diffraction"] else "off"},
  refraction {"on" if radio["refraction"] else "off"},
  diffuse reflection {"on" if radio["diffuse_reflection"] else "off"};
  one planar map per layer.
- Materials ({radio["materials"]}): ITU concrete walls, ITU brick roofs, ITU very dry ground.
  Each building is the closed union of its cuboid boxes, cut {radio["roof_band_m"]} m below the
  roof into a concrete wall piece and a brick roof piece (see
  `uram_sim/radio/sionna_backend.py` for why not two closed meshes).
- Convergence: every field averages independent runs (each transmitter randomly rotated,
  so the ray lattice differs); the two halves of the runs are compared on valid cells.

| split | scenes built | transmitters | rays per tx | half-budget RMS dB (median / p90) | flips % (median) | build h |
|---|---|---|---|---|---|---|
{chr(10).join(rows)}

The half-budget figures compare two estimates with half the rays each; the shipped
field uses all of them, so its run-to-run difference is about 1/√2 of these.

Choices, measured in the experiments below (`scripts/radio_experiments.py`): brick roofs
instead of all-concrete change the fields by less than the Monte Carlo noise and are
kept because the paper specifies them; diffuse reflection (scattering coefficient 0.3)
fills about a fifth of the no-ray cells but raises the run-to-run noise at the same ray
budget and costs about 20 % more, so it is off.
{extra_sections}
## Sources and attribution
Real scenes are tiles of the city scenes that ship with sionna-rt (Apache-2.0), which
were made from OpenStreetMap data: © OpenStreetMap contributors, ODbL 1.0
(https://www.openstreetmap.org/copyright). Derived building data stays under the ODbL.
Procedural scenes are generated by uram-sim from a seed.
"""
    path = folder / "card.md"
    atomic_write_text(path, text)
    return path
