"""``summary.json`` of a run, and its human-readable table."""

from __future__ import annotations

import json
import signal
from pathlib import Path

from protocol import cost
from protocol.config import Config
from protocol.envs import OUTCOMES, env_facts
from protocol.guard import THREAD_DIED_EXIT
from protocol.records import read_json_lines


def expert_summary(run_dir: Path) -> dict:
    """What the expert services say about themselves at exit (``expert/<id>.stats.json``): answers, a
    person's answers, fallbacks by source, the person's flights (taken, ended by each rule, ended by the
    lease while the page was live, paused while the page was silent), what the page refused, the
    response latency (request → answer, a person's wait) and the key → env latency, p50/p99 in ms
    (latencies of expert "0", the one a local run starts)."""
    by_id = {p.name.removesuffix(".stats.json"): json.loads(p.read_text())
             for p in sorted((run_dir / "expert").glob("*.stats.json"))}
    experts = list(by_id.values())
    total = lambda key: sum(int(v.get(key, 0)) for v in experts)  # noqa: E731

    def by_name(prefix: str) -> dict[str, int]:
        names = sorted({k.removeprefix(prefix) for v in experts for k in v if k.startswith(prefix)})
        return {name: total(prefix + name) for name in names}

    first = by_id.get("0", {})
    latency = {name: {q: first[f"{name}_{q}_ms"] for q in ("p50", "p99") if f"{name}_{q}_ms" in first}
               for name in ("wait", "key_to_env")}
    return {"answers": total("answers"), "human_answers": total("human_answers"), "fallbacks": by_name("fallback_"),
            "takeovers": total("takeovers"), "ends": by_name("ended_"), "lease_ends_live": total("lease_ends_live"),
            "lease_lapses": total("lease_lapses"), "page_refused": total("page_refused"),
            "page_dropped": total("page_dropped"), "response_latency_ms": latency["wait"],
            "key_to_env_ms": latency["key_to_env"]}


def _gaps(episodes: list[dict]) -> list[int]:
    """The gaps between handovers (``EpisodeSummary.gaps``) of the logged episodes; an episode logged by
    a version before them has none known (its handovers cost the whole allowance)."""
    return [g for e in episodes for g in e.get("gaps", [])]


def human_cost(cfg: Config, stats: dict, expert: dict, episodes: list[dict], render_fps: float) -> dict:
    """What the run cost a person (``protocol.cost``), over the whole run and up to the solve, at the pace
    a person flies it. Over the run: the learner's stored expert steps and the actors' handovers and steps
    an expert watched (an episode the run's end cut short included), with the gaps between handovers of
    the logged episodes (no more of them than the actors' handovers: a failed run may have no totals). To
    the solve: the training episodes the learner had received by the solving evaluation's env steps (as
    the report counts expert steps to solve).

    The reaction allowance per handover of a robot-gated method is the page's measured response latency
    (request → a person's answer, p50) when a person answered, else ``cost.DEFAULT_REACTION_S``."""
    gate, pace = cfg.method.gate, cfg.flying_pace(render_fps)
    latency = expert["response_latency_ms"]
    measured = cfg.expert.backend == "human" and expert["human_answers"] > 0 and "p50" in latency
    reaction_s, reaction_from = cost.reaction_seconds(latency["p50"] if measured else None)
    reaction_steps = reaction_s * pace
    handovers = stats.get("handovers", 0)
    run = cost.cost(gate, stats.get("env_steps", 0), stats.get("expert_steps", 0), handovers,
                    reaction_steps, watched=stats.get("watched", 0), gaps=_gaps(episodes)[:handovers])
    solved_at = stats.get("solved_at_env_steps")
    to_solve = None
    if solved_at is not None:
        seen = [e for e in episodes if e["learner_env_steps"] <= solved_at]
        to_solve = cost.cost(gate, solved_at, sum(e["expert_steps"] for e in seen), sum(e["handovers"] for e in seen),
                             reaction_steps, watched=sum(e["watched"] for e in seen), gaps=_gaps(seen)).as_dict(pace)
    budget = cost.budget_steps(cfg.control.expert_budget, pace)
    return {"gate": gate, "pace_hz": pace, "reaction_s": round(reaction_s, 3),
            "reaction_from": reaction_from,
            "run": run.as_dict(pace), "to_solve": to_solve,
            "expert_budget": {"given": cfg.control.expert_budget, "steps": budget, "seconds": round(budget / pace, 1)}}


def ended_cleanly(process: dict) -> bool:
    """Exit 0, or 128 + SIGTERM after the launcher's own SIGTERM at the end (a straggler that stopped when told)."""
    return process["exit_code"] == 0 or (process.get("stopped_by") == "SIGTERM"
                                         and process["exit_code"] == 128 + signal.SIGTERM)


def build_summary(run_dir: Path, cfg: Config, children: list, metrics: dict, launcher_errors: int,
                  wall_seconds: float, failure: str | None, interrupted: bool, parts: list[dict]) -> dict:
    """Merge the learner's stats, every process's record and the roles' last metrics. The learner's
    stats cover the whole run; ``parts`` are the launches it took (one per ``--resume``), each with its
    processes; ``restarts`` counts the crashed processes restarted over all parts."""
    stats_path = run_dir / "learner_stats.json"
    stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    processes = [c.record() for c in children]
    status = "interrupted" if interrupted else "failed" if failure or not stats else "ok"
    if status == "ok" and not all(ended_cleanly(p) for p in processes):
        status, failure = "failed", "a process exited with a non-zero code"
    role_errors = sum(int(v.get("protocol_errors", 0)) for (role, _), v in metrics.items() if role != "learner")
    env_steps = stats.get("env_steps", 0)
    expert = expert_summary(run_dir)
    episodes = read_json_lines(run_dir / "episodes.jsonl")[0]
    return {
        "status": status,
        "failure": failure,
        "run_dir": str(run_dir),
        "env_steps": env_steps,
        "expert_steps": stats.get("expert_steps", 0),
        "expert_share": stats.get("expert_steps", 0) / env_steps if env_steps else 0.0,
        "episodes": stats.get("episodes", 0),
        "outcomes": stats.get("outcomes", dict.fromkeys(OUTCOMES, 0)),
        "steps_by_source": stats.get("steps_by_source", {}),
        "expert": expert,
        "handovers": stats.get("handovers", 0),
        "watched": stats.get("watched", 0),
        "human_cost": human_cost(cfg, stats, expert, episodes, env_facts(cfg.run.env_id).render_fps),
        "preloaded_expert_rows": stats.get("preloaded_expert_rows", 0),
        "guidance": stats.get("guidance"),
        "solve_threshold": stats.get("solve_threshold"),
        "transitions": stats.get("transitions", {"sent": 0, "stored": 0, "lost": 0, "duplicated": None}),
        "actor_env_steps": stats.get("actor_env_steps", 0),
        "logical_actors": len(stats.get("actors", {})),
        "actor_processes": cfg.run.actors,
        "episode_summaries": stats.get("episode_summaries", {"finished": 0, "logged": 0, "resends_dropped": 0}),
        "eval_results": stats.get("eval_results", {"logged": 0, "resends_dropped": 0}),
        "aborted": stats.get("aborted", 0),
        "redone_updates": stats.get("redone_updates", 0),
        "restarts": sum(p["restarts"] for part in parts for p in part["processes"]),
        "thread_deaths": sum(c["exit_code"] == THREAD_DIED_EXIT for part in parts for p in part["processes"]
                             for c in p["crashes"]),
        "recovery_problems": stats.get("recovery_problems", []),
        "protocol_errors": stats.get("learner_protocol_errors", 0) + role_errors + launcher_errors,
        "weight_version": stats.get("weight_version", 0),
        "learner_updates": stats.get("learner_updates", 0),
        "expert_trust": stats.get("expert_trust"),
        "replay": stats.get("replay"),
        "actor_weight_versions": {k: v["weight_versions"] for k, v in stats.get("actors", {}).items()},
        "expert_timeouts": sum(v["expert_timeouts"] for v in stats.get("actors", {}).values()),
        "evals": [{k: e[k] for k in ("env_steps", "mean_return", "std_return", "episodes", "weight_version")}
                  for e in stats.get("evals", [])],
        "final_eval": stats.get("final_eval"),
        "best_eval": stats.get("best_eval"),
        "last_eval": stats.get("last_eval"),
        "best_checkpoint": stats.get("best_checkpoint"),
        "solved_at_env_steps": stats.get("solved_at_env_steps"),
        "solved_checkpoint": stats.get("solved_checkpoint"),
        "wall_seconds": round(sum(part["wall_seconds"] for part in parts[:-1]) + wall_seconds, 1),
        "processes": processes,
        "parts": [{k: part[k] for k in ("started", "wall_seconds", "status")} for part in parts],
        "config": cfg.to_dict(),
    }


def _percentiles(latency: dict) -> str:
    return f"p50 {latency['p50']:.0f} ms, p99 {latency['p99']:.0f} ms" if latency else "-"


def _cost_text(c: dict) -> str:
    mean = "" if c["mean_handover_steps"] is None else f" (mean {c['mean_handover_steps']:.1f} steps)"
    return (f"flown {c['flown']:,} steps ({c['flown_s']:.0f} s) in {c['handovers']:,} handovers{mean}; "
            f"attended {c['attended']:,} steps ({c['attended_s']:.0f} s)")


def cost_rows(summary: dict) -> list[tuple[str, str]]:
    """The table's rows about what the run cost a person (none for a method without an expert)."""
    h = summary.get("human_cost")
    if h is None or h["gate"] == "none":
        return []
    reaction = f"{h['reaction_s']:g} s reaction per handover, {h['reaction_from']}"
    rule = (f"flown + {reaction}, less where a handover came sooner after the last" if h["gate"] == "robot"
            else f"flown + {reaction}" if h["gate"] == "demo"
            else "the steps the expert watched (it watches and decides at every step while an actor's budget share "
                 "lasts, at none after)")
    budget = h["expert_budget"]
    return [("person's cost", _cost_text(h["run"])),
            ("  to solve", _cost_text(h["to_solve"]) if h["to_solve"] else "not solved"),
            ("  attended is", f"{h['gate']}-gated: {rule}; seconds at {h['pace_hz']:g} Hz"),
            ("expert budget", f"{budget['steps']:,} steps ({budget['seconds']:g} s of flying), given as "
                              f"{budget['given']!r}")]


def operator_rows(summary: dict) -> list[tuple[str, str]]:
    """The table's rows about a person as the expert and the guidance datasets (none if not used)."""
    rows = []
    if summary["config"]["expert"]["backend"] == "human":
        e = summary["expert"]
        rows += [("human answers", f"{e['human_answers']:,}"),
                 ("fallbacks", ", ".join(f"{k} {v:,}" for k, v in e["fallbacks"].items()) or "none"),
                 ("flights", f"{e['takeovers']:,}, ended by " + (", ".join(f"{k} {v:,}" for k, v in e["ends"].items())
                                                                 or "-")
                  + f"; {e['lease_ends_live']:,} by the lease while the page was live, "
                    f"{e['lease_lapses']:,} paused for a silent page"),
                 ("page refused", f"{e['page_refused']:,} connections, {e['page_dropped']:,} messages dropped"),
                 ("response latency", _percentiles(e["response_latency_ms"])),
                 ("key to env", _percentiles(e["key_to_env_ms"]))]
    if summary.get("preloaded_expert_rows"):
        rows.append(("preloaded expert rows", f"{summary['preloaded_expert_rows']:,}"))
    if summary.get("guidance"):
        rows.append(("guidance dataset", f"{summary['guidance']['rows']:,} rows in {summary['guidance']['path']}"))
    return rows


def replay_rows(summary: dict) -> list[tuple[str, str]]:
    """The table's row about the replay at the run's end: how full, and whether the expert's rows survived."""
    r = summary.get("replay")
    if r is None:
        return []
    bound = (f"protected up to {r['protected_expert_rows']:,}" if r["protected_expert_rows"]
             else "not protected")
    return [("replay", f"{r['rows']:,} of {r['capacity']:,} rows; the expert's {r['expert_rows']:,} held, "
                       f"{r['expert_rows_lost']:,} overwritten ({bound})")]


def trust_rows(summary: dict) -> list[tuple[str, str]]:
    """The table's row about the learner's trust in its expert (``learner/trust.py``): now, its lowest of
    the run (a summary of before udwer kept it: not shown), the verdicts, and whether the Q-filter was on."""
    t = summary.get("expert_trust")
    if not t or not t["rows"]:
        return []
    since = t["filter_since_update"]
    steered = ("Q-filter off" if since is None else "Q-filter on from the start" if since == 0
               else f"Q-filter on since update {since:,}")
    lowest = f" (lowest {t['lowest']:.3f})" if "lowest" in t else ""
    return [("expert trust", f"{t['value']:.3f}{lowest}; {100 * t['pass_share']:.1f} % of {t['rows']:,} "
                             f"verdicts passed; {steered}")]


def final_row(summary: dict) -> str:
    """The final evaluation, and which weights it played: with ``eval.deliver = "best"`` those of the best
    full evaluation, played again on fresh episodes."""
    final = summary["final_eval"]
    if not final:
        return "none"
    row = f"{final['mean_return']:.1f} ± {final['std_return']:.1f} over {final['episodes']} episodes"
    if summary["config"]["eval"]["deliver"] == "best":
        best = summary.get("best_eval") or {}
        last = summary.get("last_eval")
        row += (f", the best evaluated weights (v{final['weight_version']} at {final['env_steps']:,} env steps, "
                f"{best.get('mean_return', float('nan')):.1f} when chosen; "
                f"{summary.get('best_checkpoint') or 'not kept: see the learner log'}); "
                + (f"the last weights {last['mean_return']:.1f}" if last else "the last weights not evaluated"))
    return row


def format_table(summary: dict) -> str:
    t, o = summary["transitions"], summary["outcomes"]
    rows = [
        ("status", summary["status"] + (f" ({summary['failure']})" if summary["failure"] else "")),
        ("algorithm", f"{summary['config']['run']['algo']} on {summary['config']['run']['env_id']}"),
        ("actors", f"{summary['logical_actors']} logical in {summary['actor_processes']} process(es) of "
                   f"{summary['config']['actor']['envs']} env(s)"),
        ("env steps", f"{summary['env_steps']:,}"),
        ("expert steps", f"{summary['expert_steps']:,} ({100 * summary['expert_share']:.1f}%)"),
        ("episodes", f"{summary['episodes']:,}  " + " / ".join(f"{k} {v}" for k, v in o.items())),
        ("steps by source", ", ".join(f"{k} {v:,}" for k, v in summary["steps_by_source"].items()) or "-"),
        *cost_rows(summary),
        *operator_rows(summary),
        ("transitions", f"sent {t['sent']:,}  stored {t['stored']:,}  lost {t['lost']}  duplicated "
                        + ("not measured (counted at the run's end)" if t["duplicated"] is None else str(t["duplicated"]))),
        ("faults", f"restarts {summary['restarts']}  thread deaths {summary['thread_deaths']}  "
                   f"aborted episodes {summary['aborted']}  "
                   f"redone updates {summary['redone_updates']:,}  parts {len(summary['parts'])}"),
        ("learner updates", f"{summary['learner_updates']:,}  (weight version {summary['weight_version']})"),
        *replay_rows(summary),
        *trust_rows(summary),
        ("protocol errors", str(summary["protocol_errors"])),
        ("final greedy eval", final_row(summary)),
        ("solved at", f"{summary['solved_at_env_steps']:,} env steps (those weights: {summary['solved_checkpoint']})"
         if summary["solved_at_env_steps"] is not None else
         "not solved" + (f" (threshold {summary['solve_threshold']:g})" if summary["solve_threshold"] is not None
                         else " (no solve threshold: the env defines none, run.solve_threshold unset)")),
        ("wall time", f"{summary['wall_seconds']:.0f} s"),
        ("processes", ", ".join(f"{p['role']}:{p['id']}={p['exit_code']}" for p in summary["processes"])),
        ("run directory", summary["run_dir"]),
    ]
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)
