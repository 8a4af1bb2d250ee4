"""What the summary says of the policy a run delivers (``eval.deliver``): which weights the final
evaluation played, and the last weights' own evaluation beside it."""

from __future__ import annotations

import json

from deploy.comparison import eval_curve
from deploy.report import Run
from deploy.summary import final_row
from learner.progress import Progress
from protocol.config import load_config


def record(version: int, mean: float, episodes: int = 100, final: bool = False) -> dict:
    return {"weight_version": version, "env_steps": 250 * version, "episodes": episodes, "mean_return": mean,
            "std_return": 10.0, "outcomes": {"success": episodes}, "final": final}


STATS = {"weight_version": 40, "evals": [record(10, 230.0), record(40, 5.0, episodes=10), record(40, 170.0)],
         "final_eval": record(10, 221.0, final=True), "best_eval": record(10, 230.0)}


def progress(replayed_final: bool) -> Progress:
    books = Progress(200.0, 100, 0, replayed_final=replayed_final)
    for r in [*STATS["evals"], STATS["final_eval"]]:
        books.on_eval(r)
    return books


def test_the_last_weights_are_their_full_candidate_evaluation_or_with_deliver_final_the_final_one():
    assert progress(True).last_weights_eval(40) == record(40, 170.0)
    assert progress(True).last_weights_eval(41) is None
    assert progress(False).last_weights_eval(40) == STATS["final_eval"]


def test_the_delivered_weights_are_chosen_by_their_last_full_evaluation_never_a_screen():
    books = progress(True)
    assert books.best_eval == record(10, 230.0)
    books.on_eval(record(40, 240.0, final=True))
    assert books.best_eval == record(40, 170.0)


def test_the_table_row_names_the_delivered_weights_their_score_when_chosen_and_the_last_weights():
    summary = {"config": load_config().to_dict(), **STATS, "last_eval": record(40, 170.0),
               "best_checkpoint": "runs/x/checkpoints/best.ckpt"}
    assert final_row(summary) == ("221.0 ± 10.0 over 100 episodes, the best evaluated weights (v10 at 2,500 env "
                                  "steps, 230.0 when chosen; runs/x/checkpoints/best.ckpt); the last weights 170.0")
    final = {**summary, "config": load_config(None, ['eval.deliver="final"']).to_dict()}
    assert final_row(final) == "221.0 ± 10.0 over 100 episodes"
    assert final_row({**summary, "final_eval": None}) == "none"


def test_the_curve_leaves_out_a_final_evaluation_that_replays_earlier_weights(tmp_path):
    (tmp_path / "evals.jsonl").write_text("".join(json.dumps(r) + "\n" for r in
                                                  [record(10, 230.0), record(40, 170.0), record(10, 221.0, final=True)]))
    episodes = [{"learner_env_steps": 5000 * i, "expert_steps": 100} for i in range(1, 3)]
    for deliver, returns, flown in (("best", [230.0, 170.0], [0, 200]), ("final", [230.0, 221.0, 170.0], [0, 0, 200])):
        summary = {"config": load_config(None, [f'eval.deliver="{deliver}"']).to_dict()}
        curve = eval_curve(Run(tmp_path, "udwer", 0, summary, episodes))
        assert curve is not None and curve[1].tolist() == returns and curve[0].tolist() == flown
