"""benchmarks/storage.py at a reduced size: it runs, round-trips every format, and reports
every flipped byte either as an error or as harmless (records intact), never silently."""

from __future__ import annotations

import importlib.util
import json
import sys

from conftest import REPO


def _bench():
    spec = importlib.util.spec_from_file_location(
        "storage_bench", REPO / "benchmarks" / "storage.py"
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up there
    spec.loader.exec_module(mod)
    return mod


def test_storage_benchmark_small(tmp_path):
    bench = _bench()
    out = tmp_path / "storage.json"
    bench.main(bench.Args(scenes=2, shard_size=1, small=True, repeats=1, out=out,
                          workdir=tmp_path / "work"))  # fmt: skip
    result = json.loads(out.read_text())
    assert {(r["group"], r["format"]) for r in result["rows"]} == {
        (g, f) for g in ("core", "vlm", "cam") for f in bench.FORMATS
    }
    assert all(r["file_bytes_per_scene"] > 0 and r["warm_scenes_per_s"] > 0 for r in result["rows"])
    for key, cases in result["corruption"].items():
        for c in cases:
            assert not c["silent_corruption"], (key, c)
            if key.startswith("cfs/") and c["detected"]:
                assert c["names"]["file"], (key, c)
                if c["case"] == "flip" and c["at_fraction"] >= 0.25:
                    assert c["names"]["scene"], (key, c)
        if key.startswith("cfs/"):  # every flipped byte lies in a checksummed part
            assert all(c["detected"] for c in cases), key
    for group in ("vlm", "cam"):  # a payload flip names the field
        assert result["corruption"][f"cfs/{group}"][2]["names"]["field"]
    assert result["load_average_before"] and result["matmul_2048_f32_flops_per_s"] > 0
