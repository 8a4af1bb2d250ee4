"""``udwer bench --quick --json`` runs every measurement and reports every key (no timing asserted)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from conftest import reap_group

LEARNER_KEYS = ("learner_updates_per_s", "learner_updates_per_s_old", "learner_samples_per_s",
                "learner_flop_limit_updates_per_s", "learner_flop_ratio", "matmul_gflop_s")


@pytest.mark.system
def test_quick_bench_reports_every_hot_path() -> None:
    proc = subprocess.Popen([sys.executable, "-m", "deploy.cli", "bench", "--quick", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=300)
    finally:
        reap_group(proc)
    assert proc.returncode == 0, err
    result = json.loads(out)
    assert result["quick"] is True
    for key in LEARNER_KEYS:
        assert set(result[key]) == {"128", "256", "512"}, key
        assert all(v > 0 for v in result[key].values()), key
        if result["usable_cores"] >= 2:
            assert set(result[f"{key}_2threads"]) == {"128", "256", "512"}, key
    for key in ("imitation_updates_per_s", "imitation_updates_per_s_old"):
        assert set(result[key]) == {"128", "256", "512"} and all(v > 0 for v in result[key].values()), key
    assert result["imitation_expert_rows"] > 0
    assert result["learner_flop_per_update"]["128"] == 681_984 * 128
    assert result["learner_buffer_rows"] > 0
    for key in ("intervention_rtt_ms", "zenoh_query_rtt_ms", "weights_broadcast_ms", "weights_encode_ms"):
        assert 0 < result[key]["p50"] <= result[key]["p99"], key
    assert result["weights_bytes"] > 4 * (8 * 256 + 256 * 256 + 256 * 4)
    assert result["env_steps_per_s_raw"] > 0 and result["actor_steps_per_s"] > 0
    assert result["actor_ratio"] == pytest.approx(result["actor_steps_per_s"] / result["env_steps_per_s_raw"])
    assert set(result["actor_steps_per_s_envs"]) == set(result["actor_ratio_envs"]) == {"1", "8", "32"}
    for n, steps in result["actor_steps_per_s_envs"].items():
        assert steps > 0 and result["actor_ratio_envs"][n] == pytest.approx(steps / result["env_steps_per_s_raw"])
    assert result["actor_steps_per_s"] == result["actor_steps_per_s_envs"]["1"]
    assert result["credit_put_us"] > 0
    assert set(result["levers_us"]) == {"masks_bernoulli", "masks_sfc64_16bit", "clip_and_adam_torch",
                                        "clip_and_adam_flat", "sample_one_batch", "sample_16_per_call"}
    assert set(result["layer_norm_updates_per_s"]) == {"128", "256", "512"}
    for rates in [*result["layer_norm_updates_per_s"].values(), result["layer_norm_mc_pass_us_8_envs"]]:
        assert set(rates) == {"plain", "layer_norm"} and all(v > 0 for v in rates.values())
    assert set(result["update_options_updates_per_s"]) == {"128", "256", "512"}
    for rates in result["update_options_updates_per_s"].values():
        assert set(rates) == {"plain", "learner.target_tau=0.005", "learner.churn_weight=0.1", "both"}
        assert all(v > 0 for v in rates.values())
    assert result["learner_ingest_us_per_chunk"] > 0 and result["chunk_bytes"] > 64 * 8 * 4 * 2
    assert set(result["scaling"]) == {"1", "2", "4"}
    for rates in result["scaling"].values():
        assert rates["env_steps_per_s"] > 0 and rates["learner_updates_per_s"] > 0 and rates["wall_s"] > 0
        assert 0 < rates["learner_train_share"] <= 1 and rates["learner_cpu_share"] > 0
    assert result["time_to_solve_s"] is None and result["solved_at_env_steps"] is None
