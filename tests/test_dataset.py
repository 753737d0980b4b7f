"""Radio datasets: the shipped fixture, resumable and extendable builds, verification."""

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from uram_sim.city import GridSpec
from uram_sim.cli import main
from uram_sim.radio.dataset import (
    DATASETS_DIR,
    DatasetConfig,
    DatasetError,
    Quality,
    build_dataset,
    load_manifest,
    manifest_config,
    threads_per_worker,
    verify_dataset,
)
from uram_sim.radio.field import load_shard


def micro_config(tx: int = 1) -> DatasetConfig:
    q = Quality(tx, 60_000, 2)
    return DatasetConfig(
        name="micro",
        seed=3,
        real_sources=(),
        real_scenes=0,
        procedural_styles=("residential",),
        total_scenes=2,
        test_fraction=0.5,
        rl_scenes=0,
        quality={"train": q, "rl": q, "eval": q},
        eval_episode_tx=1,
        grid=GridSpec(cell_m=20.0, shape=(10, 10), layer_heights_m=(20.0,)),
    )


def test_the_shipped_fixture_verifies():
    folder = DATASETS_DIR / "fixture"
    lines = verify_dataset(folder)
    assert "4 shards verified" in lines[0]
    manifest = load_manifest(folder)
    assert {s["split"] for s in manifest["scenes"]} == {"train", "rl", "eval"}
    assert manifest_config(manifest).name == "fixture"
    s = manifest["scenes"][0]
    fields = load_shard(folder / s["shard"], s["sha256"])
    assert fields.gain_db.shape == (2, 2, 25, 25)
    assert (folder / "card.md").read_text().startswith("# Dataset card: fixture")
    episode = manifest["episodes"][0]
    assert episode["start_m"][2] == 20.0 and episode["tx"] < s["tx_count"]


def test_tampering_is_caught(tmp_path):
    copy = tmp_path / "fixture"
    shutil.copytree(DATASETS_DIR / "fixture", copy)
    shard = next((copy / "fields").glob("*.npz"))
    shard.write_bytes(shard.read_bytes()[:-10])
    with pytest.raises(DatasetError, match="checksum mismatch"):
        verify_dataset(copy)
    assert main(["dataset", "verify", str(copy)]) == 2


def test_build_resumes_and_extends(tmp_path):
    folder = tmp_path / "micro"
    build_dataset(micro_config(), folder, max_scenes=1, show_bar=False, progress=lambda _: None)
    manifest = load_manifest(folder)
    built = [s for s in manifest["scenes"] if s["sha256"]]
    assert len(built) == 1
    with pytest.raises(DatasetError, match="has no shard yet"):
        verify_dataset(folder)
    assert verify_dataset(folder, require_complete=False)
    first = folder / built[0]["shard"]
    stamp = first.stat().st_mtime_ns
    build_dataset(micro_config(), folder, show_bar=False, progress=lambda _: None)
    assert first.stat().st_mtime_ns == stamp  # finished shards are skipped
    verify_dataset(folder)
    before = load_shard(first).gain_db
    build_dataset(micro_config(tx=2), folder, show_bar=False, progress=lambda _: None)
    after = load_shard(first)
    assert after.num_tx == 2 and np.array_equal(after.gain_db[0], before[0])  # extended, not redone
    seed = built[0]["seed"]
    assert after.metadata["seed_by_tx"] == [seed, seed + 1000]  # each part's trace seed, not the last one's
    assert len(after.metadata["drjit_threads_by_tx"]) == 2
    verify_dataset(folder)


def test_on_one_drjit_thread_a_build_is_the_same_bit_for_bit(tmp_path):
    import drjit as dr

    threads = dr.thread_count()
    shards = []
    for copy in ("a", "b"):
        build_dataset(micro_config(tx=2), tmp_path / copy, show_bar=False, progress=lambda _: None, drjit_threads=1)
        assert dr.thread_count() == threads  # the process's count is set back
        manifest = load_manifest(tmp_path / copy)
        shards.append([load_shard(tmp_path / copy / s["shard"]) for s in manifest["scenes"]])
    for a, b in zip(*shards, strict=True):
        assert a.metadata["drjit_threads_by_tx"] == b.metadata["drjit_threads_by_tx"] == [1, 1]
        assert np.array_equal(a.gain_db, b.gain_db) and a.convergence == b.convergence
    with pytest.raises(ValueError, match="drjit_threads must be at least 1, got 0"):
        build_dataset(micro_config(), tmp_path / "c", show_bar=False, drjit_threads=0)


def test_local_workers_share_the_cores_among_their_ray_tracers():
    assert threads_per_worker(1, "local", cores=16) is None  # one worker: Dr.Jit's own, every core
    assert threads_per_worker(2, "local", cores=2) == 1
    assert threads_per_worker(3, "local", cores=16) == 5
    assert threads_per_worker(4, "local", cores=2) == 1
    assert threads_per_worker(1, "ray", cores=16) == 1  # Ray reserves one CPU a task


def test_an_extension_stays_in_the_splits_built(tmp_path):
    folder = tmp_path / "micro"
    build_dataset(micro_config(), folder, show_bar=False, progress=lambda _: None)
    build_dataset(micro_config(tx=2), folder, splits=["train"], show_bar=False, progress=lambda _: None)
    counts = {s["split"]: (s["tx_count"], s["tx_done"]) for s in load_manifest(folder)["scenes"]}
    assert counts == {"train": (2, 2), "eval": (1, 1)}
    verify_dataset(folder)
    with pytest.raises(DatasetError, match="do not exist"):
        build_dataset(micro_config(), folder, splits=["training"], show_bar=False)


def test_dataset_cli_info_and_verify(capsys):
    assert main(["dataset", "info", "fixture"]) == 0
    out = capsys.readouterr().out
    assert "4 scenes" in out and "eval: 1/1 scenes built" in out
    assert (
        "traced at 2.4 GHz, max depth 3, diffraction on, materials concrete_brick, 5 transmitter(s) a solver call"
        in out
    )
    assert main(["dataset", "verify", "fixture"]) == 0
    assert main(["dataset", "verify", "no-such-dataset"]) == 2
    assert "no dataset at" in capsys.readouterr().err


def test_uram150_plan_follows_the_benchmark_protocol():
    manifest = load_manifest(DATASETS_DIR / "uram-150")
    splits = [s["split"] for s in manifest["scenes"]]
    assert (splits.count("train"), splits.count("rl"), splits.count("eval")) == (105, 10, 35)
    assert sum(s["source"].startswith("sionna:") for s in manifest["scenes"]) >= 60
    assert len(manifest["episodes"]) == 175
    q = {s["split"]: (s["tx_count"], s["samples_per_tx"]) for s in manifest["scenes"]}
    assert q["train"][0] == 10 and q["rl"][0] == 10 and q["eval"] == (5, 40_000_000)
    assert all(len(s["transmitters"]) == 25 for s in manifest["scenes"])
    json.dumps(manifest)  # plain JSON
    assert replace(micro_config(), name="x").name == "x"


@pytest.mark.slow
def test_build_on_a_local_ray_instance(tmp_path):
    ray = pytest.importorskip("ray", reason="make setup installs ray (the [ray] extra)")
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        build_dataset(micro_config(), tmp_path / "micro", executor="ray", show_bar=False, progress=lambda _: None)
    finally:
        ray.shutdown()
    lines = verify_dataset(tmp_path / "micro")
    assert "2 shards verified" in lines[0]


def test_a_build_cannot_change_the_ray_budget(capsys):
    assert main(["dataset", "build", "--name", "fixture", "--samples", "1e6"]) == 2
    assert "planned with [200000] rays" in capsys.readouterr().err


def test_a_transmitter_inside_a_building_fails_verify_and_a_retrace_places_it_again(tmp_path):
    from uram_sim.city.cityfile import load_city
    from uram_sim.city.cuboids import cuboid_city
    from uram_sim.radio.dataset import save_manifest

    folder = tmp_path / "micro"
    build_dataset(micro_config(), folder, show_bar=False, progress=lambda _: None)
    manifest = load_manifest(folder)
    scene, other = manifest["scenes"]
    untouched = (folder / other["shard"]).stat().st_mtime_ns
    # bury the first transmitter in a building's box, as the footprint-based placement could
    # (a courtyard block's one box covers its yard)
    inside = cuboid_city(load_city(folder / scene["city"])).boxes[0]
    scene["transmitters"][0]["position_m"] = [*inside.center_xy_m, 1.0]
    save_manifest(folder, manifest)
    with pytest.raises(DatasetError, match=rf"{scene['id']}: transmitters #0 in .* --retrace {scene['id']}"):
        verify_dataset(folder)
    lines = []
    build_dataset(micro_config(), folder, show_bar=False, progress=lines.append, retrace=[scene["id"]])
    assert any("transmitters placed again" in line for line in lines)
    verify_dataset(folder)
    again = load_manifest(folder)["scenes"]
    assert again[0]["transmitters"][0]["position_m"] != [*inside.center_xy_m, 1.0] and again[0]["tx_done"] == 1
    assert (folder / other["shard"]).stat().st_mtime_ns == untouched  # only the scene named is traced again
    with pytest.raises(DatasetError, match="retrace: micro has no scene s999"):
        build_dataset(micro_config(), folder, show_bar=False, retrace=["s999"])
