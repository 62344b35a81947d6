"""The ``camappo`` command line.

    camappo run                  the main job: the paper's tables from the committed policies
    camappo simulate [...]       random-policy episodes: outcomes and throughput
    camappo bench [...]          policy steps per second at several batch sizes
    camappo fidelity [...]       does the fast backend match highway-env?
    camappo train --algo A --out DIR [...]   train MAPPO / Ad-MAPPO / CA-MAPPO / MAACKTR
    camappo evaluate RUN_DIR [--k K]         the paper's three test scenarios
    camappo attack RUN_DIR --target T --k K  train a learned adversary against a run
    camappo summarize RUN_DIR... [--k K]     evaluate runs; results/summary.json and .md
    camappo render RUN_DIR --out ep.gif      an animation of one episode
    camappo reproduce --preset quick|paper   the paper's grid, evaluated, with REPORT.md
    camappo report DIR                       rebuild a reproduction's report

Scenario fields can be changed on any command with ``--set FIELD=VALUE`` (repeatable), e.g.
``--set av_count="(5, 5)" --set attack_target=first-straight --set attack_k=1.0``, and the
traffic chosen by name with ``--traffic NAME`` (sparse, paper, dense, congested, mixture).
"""

from __future__ import annotations

import argparse
import os
import sys

from camappo import stats
from camappo.configs import CONFIGS
from camappo.experiments.rundir import WEIGHT_FILES
from camappo.experiments.train import ADVERSARY_STEPS
from camappo.scenario import (
    ATTACK_TARGETS, EVAL_ATTACKS, PAPER_TRAIN_ATTACK, TEST_SCENARIOS, TRAFFIC_MODES,
    TRAIN_ATTACK_TARGETS, ScenarioError,
)
from camappo.util import markdown_table

# camappo evaluate --target: the attacked AV(s), and the test scenario that attacks them
EVAL_TARGETS = {ATTACK_TARGETS[code]: name for name, code in TEST_SCENARIOS.items()
                if name != "ideal"}


def _add_traffic(p: argparse.ArgumentParser) -> None:
    # not argparse choices: the error names the field, the value and the allowed names
    p.add_argument("--traffic", default=None, metavar="NAME",
                   help="the traffic mode: " + ", ".join(
                       f"{n} ({m.about})" for n, m in TRAFFIC_MODES.items())
                   + ", mixture (one of them per episode); default: paper, or the run's")


def _add_scenario(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="FIELD=VALUE",
        help="override a Scenario field (repeatable); values are Python literals",
    )
    _add_traffic(p)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is invalid: must be >= 1")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="camappo", description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p_run = sub.add_parser("run", help="the main job: the paper's tables and figures from the "
                                      "committed trained policies, and a short training run")
    p_run.add_argument("--out", default="runs/main", help="output folder (default runs/main)")

    p_sim = sub.add_parser("simulate", help="random-policy episodes: outcomes and throughput")
    p_sim.add_argument("--episodes", type=_positive_int, default=1000,
                       help="episodes played (default 1000)")
    p_sim.add_argument("--seed", type=int, default=0)
    p_sim.add_argument("--json", metavar="PATH", help="also write the statistics as JSON")
    _add_scenario(p_sim)

    p_bench = sub.add_parser("bench", help="policy steps per second of the fast backend")
    p_bench.add_argument("--batch", type=_positive_int, nargs="+", default=[1, 64, 1024])
    p_bench.add_argument("--steps", type=_positive_int, default=100, help="decisions per run")
    p_bench.add_argument("--repeats", type=_positive_int, default=3, help="timed runs (best kept)")
    p_bench.add_argument("--mode", choices=["step", "autoreset"], nargs="+",
                         default=["step", "autoreset"])
    p_bench.add_argument("--devices", type=_positive_int, nargs="+", default=None,
                         help="device counts to shard the batch over, each measured "
                              "(default: 1 and the number of CPU cores)")
    p_bench.add_argument("--compare", action="store_true",
                         help="also measure the highway-env backend (batch 1) and print ratios")
    p_bench.add_argument("--reference-steps", type=_positive_int, default=200,
                         help="decisions timed on the highway-env backend with --compare")
    p_bench.add_argument("--json", metavar="PATH", help="write the results as JSON")
    _add_scenario(p_bench)

    p_train = sub.add_parser("train", help="train a named configuration, or MAPPO / Ad-MAPPO / "
                             "CA-MAPPO / MAACKTR, into a run dir, or harden a trained policy "
                             "(atla)")
    p_train.add_argument("--config", choices=list(CONFIGS), default=None,
                         help="a named configuration: " + "; ".join(
                             f"{name}: {c.about}" for name, c in CONFIGS.items())
                         + ". Sets the algorithm, K_target, training attack, budget and options "
                           "(the flags given beside it override them; defence trains all its "
                           "rounds, gate both its parts: they take only --seed, --out, --set, "
                           "--traffic)")
    p_train.add_argument("--algo", default=None,
                         choices=["mappo", "ad-mappo", "ca-mappo", "maacktr", "atla"],
                         help="the learner (required without --config)")
    p_train.add_argument("--k-target", type=float, default=None,
                         help="target noise intensity (ad-mappo, ca-mappo); atla: K of the "
                              "learned adversary's box")
    p_train.add_argument("--victim", default=None, metavar="RUN_DIR",
                         help="atla: the trained run whose policy is hardened against a learned "
                              "adversary that trains beside it (its network is kept)")
    p_train.add_argument("--population", action="append", default=[], metavar="ADVERSARY_DIR",
                         help="atla, mixed hardening: a learned adversary kept frozen, one of "
                              "those that attack a share of the episodes (repeatable)")
    p_train.add_argument("--population-share", type=float, default=0.0, metavar="P",
                         help="atla: probability that an episode's attacker is one of the "
                              "--population (default 0)")
    p_train.add_argument("--gaussian-share", type=float, default=0.0, metavar="P",
                         help="atla: probability that an episode is attacked by the paper's "
                              "Gaussian noise at --k-target instead of a director (default 0)")
    p_train.add_argument("--seed", type=int, default=0)
    p_train.add_argument("--out", required=True, help="run directory")
    p_train.add_argument("--total-env-steps", type=_positive_int, default=None,
                         help="training budget in environment decisions")
    p_train.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    p_train.add_argument("--train-attack", default=None,
                         choices=list(TRAIN_ATTACK_TARGETS),
                         help="whose observation the training attack of ad-mappo / ca-mappo "
                              "(or atla's adversary) perturbs (the paper: first-straight)")
    p_train.add_argument("--curriculum", dest="curriculum", action="append", default=[],
                         metavar="FIELD=VALUE",
                         help="ca-mappo's Algorithm 1: k0, k_step, test_every (updates), "
                              "test_episodes, test_av_counts, test_policy=greedy|sample "
                              "(repeatable)")
    p_train.add_argument("--hp", "--ppo", dest="hp_overrides", action="append", default=[],
                         metavar="FIELD=VALUE",
                         help="override a field of the learner's config (PPOConfig, or "
                              "ACKTRConfig for maacktr) or a run option (select_every, "
                              "select_min_speed, select_score: checkpoint selection); repeatable")
    _add_scenario(p_train)

    p_gate = sub.add_parser("gate", help="compose two trained runs behind the V2V "
                                         "consistency gate (a defence; nothing is trained)")
    p_gate.add_argument("fast", help="the run each AV follows while its view agrees with its "
                                     "teammates'")
    p_gate.add_argument("robust", help="the run it follows once it does not")
    p_gate.add_argument("--out", required=True, help="the gated run directory to write")
    p_gate.add_argument("--threshold", type=float, default=None,
                        help="disagreement in sigma that raises the alarm (default 0.5)")

    p_att = sub.add_parser("attack", help="train a learned adversary against a trained run")
    p_att.add_argument("run_dir", help="the victim's run directory")
    p_att.add_argument("--target", default="first-straight", metavar="T",
                       help=f"attacked AV(s): {', '.join(EVAL_TARGETS)}")
    p_att.add_argument("--k", type=float, default=5.0, help="K of the box K·σ (default 5)")
    p_att.add_argument("--seed", type=int, default=0)
    p_att.add_argument("--total-env-steps", type=_positive_int, default=ADVERSARY_STEPS,
                       help=f"training budget in env decisions (default {ADVERSARY_STEPS:,})")
    p_att.add_argument("--resume", action="store_true", help="continue from the last checkpoint")
    p_att.add_argument("--policy", choices=["sample", "greedy"], default="sample",
                       help="the victim's action choice the adversary trains against: sampled "
                            "(default) or greedy (the adversary of evaluate --policy greedy; "
                            "kept in adversary/<target>_k<K>_greedy)")
    p_att.add_argument("--hp", dest="hp_overrides", action="append", default=[],
                       metavar="FIELD=VALUE", help="override a PPOConfig field (repeatable)")

    p_render = sub.add_parser("render", help="a GIF/MP4 of one episode of a trained policy")
    p_render.add_argument("run_dir")
    p_render.add_argument("--scenario", default="ideal",
                          choices=["ideal", "attack-first", "attack-second"])
    p_render.add_argument("--k", type=float, default=1.0, help="noise intensity of the attack")
    p_render.add_argument("--seed", type=int, default=0, help="seed of the evaluation stream")
    p_render.add_argument("--policy", choices=["sample", "greedy"], default="sample")
    p_render.add_argument("--fps", type=_positive_int, default=5)
    p_render.add_argument("--out", default="episode.gif", help="output file (.gif or .mp4)")
    _add_traffic(p_render)

    p_rep = sub.add_parser("reproduce", help="the paper's grid: train, evaluate, report")
    p_rep.add_argument("--preset", choices=["quick", "paper", "results", "curriculum",
                                            "robustness", "defence", "main", "traffic"],
                       default="quick",
                       help="quick (minutes), paper (the whole study), results (what results/ "
                            "holds: MAPPO, MAACKTR, Ad-/CA-MAPPO at K_target 5, 3 seeds, K = 5, "
                            "the PPO family on the recommended configuration's options), "
                            "curriculum (Ad-/CA-MAPPO at K_target 3, tested at K = 3), "
                            "robustness (the four learners at K_target 5 under every attack "
                            "and target, K = 1, 3, 5), defence (the defence, all its rounds, "
                            "3 seeds, under every attack at K = 5), main (camappo run's), "
                            "traffic (the learners in every traffic mode, with identical and "
                            "mixed drivers, and the traffic-mixture learner trained)")
    p_rep.add_argument("--out", default=None, help="output folder (default runs/<preset>)")
    p_rep.add_argument("--executor", choices=["local", "ray"], default="local",
                       help="local (default, no server) or ray (Ray Tune; RAY_ADDRESS for a "
                            "cluster)")
    p_rep.add_argument("--cpus-per-trial", type=_positive_int, default=None,
                       help="Ray resources per trial (default: this machine's cores)")
    p_rep.add_argument("--eval-k", type=float, nargs="+", default=None, metavar="K",
                       help="evaluate at these K only (default: the preset's); rerunning with "
                            "more K adds their evaluations to the finished trials")
    p_rep.add_argument("--jobs", type=_positive_int, default=1,
                       help="local executor: trials at a time, each pinned to its share of the "
                            "cores (2 finishes a grid sooner on 2 cores; default 1)")
    p_rep.add_argument("--traffic", default=None, metavar="NAME",
                       help="the traffic mode the grid trains and is evaluated in (default "
                            "paper; not with --preset traffic)")

    p_report = sub.add_parser("report", help="REPORT.md, summary.json and figures of a reproduction")
    p_report.add_argument("out", help="a reproduction's folder")

    p_sum = sub.add_parser("summarize", help="evaluate finished runs and write summary.json/.md")
    p_sum.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    p_sum.add_argument("--k", type=float, default=5.0, help="noise intensity of the attacks")
    p_sum.add_argument("--episodes", type=_positive_int, default=1000)
    p_sum.add_argument("--policy", choices=["sample", "greedy"], nargs="+",
                       default=["sample", "greedy"], help="action choices evaluated (both)")
    p_sum.add_argument("--out", default="results", help="folder for summary.json and summary.md")

    p_eval = sub.add_parser("evaluate", help="evaluate a trained run under an attack")
    p_eval.add_argument("run_dir")
    p_eval.add_argument("--k", type=float, default=1.0, help="noise intensity of the attacks")
    p_eval.add_argument("--attack", default="gaussian", metavar="NAME",
                        help=f"attack: {', '.join(EVAL_ATTACKS)} (gaussian: the paper's "
                             "Eq. 13; -coupled: the adaptive kind coupled in time)")
    p_eval.add_argument("--target", nargs="+", default=None, metavar="T",
                        help=f"attacked AV(s): {', '.join(EVAL_TARGETS)} (default: the paper's "
                             "first-straight and second-straight); the ideal scenario is always "
                             "evaluated too")
    p_eval.add_argument("--backend", choices=["jax", "highway-env"], default="jax",
                        help="jax (default; 1,000 episodes take seconds) or highway-env: the "
                             "policy on both backends from the same initial states")
    p_eval.add_argument("--episodes", type=_positive_int, default=None,
                        help="episodes per scenario (default 1000; 200 with highway-env)")
    p_eval.add_argument("--seed", type=int, default=0, help="seed of the evaluation stream")
    p_eval.add_argument("--policy", choices=["sample", "greedy"], default="sample",
                        help="sample actions from the policy (default) or take the most likely")
    p_eval.add_argument("--weights", choices=list(WEIGHT_FILES), default="kept",
                        help="which of the run's weights: kept (policy.msgpack, default) or last "
                             "(policy_last.msgpack: the last update's, beside a policy that "
                             "checkpoint selection chose); results go to "
                             "eval_k<K>_<policy>_<weights>.json")
    _add_scenario(p_eval)

    p_plan = sub.add_parser("plan", help="the model-predictive planner baseline (true state)")
    p_plan.add_argument("--episodes", type=_positive_int, default=1000)
    p_plan.add_argument("--plans", type=_positive_int, default=None,
                        help="candidate joint plans per decision (MPCConfig.n_plans, 128)")
    p_plan.add_argument("--horizon", type=_positive_int, default=None,
                        help="decisions per plan (MPCConfig.horizon, 10)")
    p_plan.add_argument("--seed", type=int, default=0, help="seed of the evaluation stream")
    p_plan.add_argument("--chunk", type=_positive_int, default=50,
                        help="episodes planned together per compiled call")
    p_plan.add_argument("--observed", default=None, metavar="SCENARIO",
                        help="the information ceiling: in this scenario (attack-first, "
                             "attack-second, attack-random) the attacked AV plans on its "
                             "observation under --set attack_kind=... and attack_k=...")
    p_plan.add_argument("--window", type=_positive_int, default=1,
                        help="with --observed: the attacked AV's estimator averages its last W "
                             "observations (1: the observation as it is)")
    p_plan.add_argument("--json", metavar="PATH", help="also write the result as JSON")
    _add_scenario(p_plan)

    p_fid = sub.add_parser("fidelity", help="compare the fast backend with highway-env")
    p_fid.add_argument("--episodes", type=_positive_int, default=200,
                       help="episodes per backend and policy in the statistical check")
    p_fid.add_argument("--skip-statistical", action="store_true",
                       help="only the deterministic scripted cases")
    p_fid.add_argument("--seed", type=int, default=0)
    p_fid.add_argument("--json", metavar="PATH", help="also write the tables as JSON")
    _add_scenario(p_fid)
    return parser


def _simulate(args, episodes: int, seed: int, json_path: str | None) -> int:
    import json

    from camappo.experiments.simulate import SimulateConfig, format_report, simulate
    from camappo.util import atomic_write_text, scenario_from_overrides

    params = scenario_from_overrides(args.overrides, args.traffic)
    stats = simulate(params, SimulateConfig(episodes=episodes, seed=seed))
    print(format_report(stats))
    if json_path:
        atomic_write_text(json_path, json.dumps(stats, indent=2) + "\n")
        print(f"wrote {json_path}")
    return 0


def _train(args) -> int:
    from camappo.experiments.train import (
        NOISELESS, Run, config_from_args, config_scenario, train_defence, train_gate,
    )

    if args.config in ("defence", "gate"):
        given = [flag for flag, value in (
            ("--algo", args.algo), ("--k-target", args.k_target), ("--victim", args.victim),
            ("--population", args.population), ("--population-share", args.population_share),
            ("--gaussian-share", args.gaussian_share), ("--train-attack", args.train_attack),
            ("--total-env-steps", args.total_env_steps), ("--hp", args.hp_overrides),
            ("--curriculum", args.curriculum)) if value]
        if given:
            what = "rounds" if args.config == "defence" else "parts"
            raise ScenarioError(f"{', '.join(given)} is invalid with --config {args.config}: "
                                f"the {args.config}'s {what} are defined in camappo/configs.py; "
                                "allowed --seed, --out, --set, --traffic, --resume")
        if args.config == "gate":
            train_gate(args.seed, args.out, args.overrides, args.traffic)
            print(f"done: the gate of seed {args.seed} in {args.out} (its parts in "
                  f"{args.out}/fast and {args.out}/robust)")
            return 0
        train_defence(args.seed, args.out, config_scenario(args.config, args.overrides,
                                                           args.traffic))
        print(f"done: the defence of seed {args.seed}; its policy in {args.out}/policy.msgpack, "
              f"its earlier rounds in {args.out}/stages/")
        return 0
    scenario = config_scenario(args.config, args.overrides, args.traffic)
    named = CONFIGS[args.config] if args.config else None
    if named is None and args.algo is None:
        raise ScenarioError("algo=None is invalid: pass --config NAME "
                            f"({', '.join(CONFIGS)}) or --algo")
    algo = args.algo or named.algo
    k_target = args.k_target
    if k_target is None and named is not None and algo not in NOISELESS:
        k_target = named.k_target
    # a noise-free learner has no training attack: the record keeps the default, as the
    # preset's runs of it do
    train_attack = args.train_attack or (named.train_attack if named and algo not in NOISELESS
                                         else PAPER_TRAIN_ATTACK)
    steps = args.total_env_steps or (named.total_env_steps if named else None)
    cfg = config_from_args(algo, k_target, args.seed, steps,
                           args.hp_overrides, train_attack, args.curriculum,
                           victim=os.path.abspath(args.victim) if args.victim else None,
                           population=[os.path.abspath(p) for p in args.population],
                           population_share=args.population_share,
                           gaussian_share=args.gaussian_share, config=args.config)
    last = Run(cfg, args.out, scenario, resume=args.resume).train()
    print(f"done: {last.get('env_steps', 0):,} env steps in {last.get('wall_s', 0.0):.0f} s; "
          f"last rollout success {last.get('episode_success', float('nan')):.2f}, "
          f"K {last.get('k', 0.0):.2f}; policy in {args.out}/policy.msgpack")
    return 0


def _gate(args) -> int:
    from camappo.experiments.rundir import write_gate

    conf = write_gate(args.fast, args.robust, args.out, args.threshold)
    print(f"wrote {args.out}/config.json: {conf['train']['fast']} while the views agree, "
          f"{conf['train']['robust']} beyond {conf['train']['threshold']:g} sigma; evaluate "
          f"with camappo evaluate {args.out} --attack bias --target all")
    return 0


def _attack(args) -> int:
    from camappo.experiments.rundir import adversary_dir
    from camappo.experiments.train import train_adversary

    # train_adversary names a bad target or victim run directory
    last = train_adversary(args.run_dir, args.target, args.k, args.total_env_steps, args.seed,
                           args.hp_overrides, resume=args.resume, policy=args.policy)
    out = adversary_dir(args.run_dir, args.target, args.k, args.policy)
    print(f"done: {last.get('env_steps', 0):,} env steps in {last.get('wall_s', 0.0):.0f} s; "
          f"team success under the attack in the last rollout "
          f"{last.get('episode_success', float('nan')):.2f}; adversary in {out}; evaluate with "
          f"camappo evaluate {args.run_dir} --attack learned --target {args.target} "
          f"--k {args.k:g}" + (" --policy greedy" if args.policy == "greedy" else ""))
    return 0


def _plan(args) -> int:
    import dataclasses
    import json

    from camappo.algos.mpc import MPCConfig
    from camappo.experiments.plan import format_report, run_planner
    from camappo.util import atomic_write_text, scenario_from_overrides

    fields = {k: v for k, v in (("n_plans", args.plans), ("horizon", args.horizon)) if v}
    cfg = dataclasses.replace(MPCConfig(), **fields)
    result = run_planner(scenario_from_overrides(args.overrides, args.traffic), cfg, args.episodes, args.seed,
                         args.chunk, observed=args.observed, window=args.window)
    print(format_report(result))
    if args.json:
        atomic_write_text(args.json, json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def rate(r: dict, name: str) -> str:
    """A rate of an evaluation row with its Wilson bounds."""
    return stats.fmt_rate(r[name], r[name + "_ci95_lo"], r[name + "_ci95_hi"])


def _evaluate(args) -> int:
    from camappo.experiments.evaluate import evaluate_run
    from camappo.experiments.rundir import eval_path, load_policy
    from camappo.util import atomic_write_text, parse_overrides, scenario_overrides

    for t in args.target or ():
        if t not in EVAL_TARGETS:
            raise ScenarioError(f"target={t!r} is invalid: allowed {', '.join(EVAL_TARGETS)}")
    scenarios = ("ideal",) + tuple(EVAL_TARGETS[t] for t in (
        args.target or ("first-straight", "second-straight")))
    overrides = scenario_overrides(args.overrides, args.traffic)
    # clear errors for a missing or corrupt run (or weights it lacks) before any work
    load_policy(args.run_dir, args.weights)
    how = ("greedy (argmax of the masked logits)" if args.policy == "greedy"
           else "sampled from the masked logits")
    which = "" if args.weights == "kept" else f" ({WEIGHT_FILES[args.weights]})"
    shown = parse_overrides(args.overrides)  # a mode's fields go by its name
    head = (f"policy{which}: {how}; attack {args.attack}, K = {args.k:g}; "
            + (f"traffic {args.traffic}; " if args.traffic else "")
            + "".join(f"{k}={v!r}; " for k, v in shown.items()))
    if args.backend == "highway-env":
        return _evaluate_backends(args, scenarios, overrides, head)
    episodes = args.episodes or 1000
    results = evaluate_run(args.run_dir, args.k, episodes, args.policy, args.seed, cache=False,
                           attack=args.attack, scenarios=scenarios,
                           overrides=overrides, weights=args.weights)["results"]
    lines = [head + f"{episodes} episodes per scenario; evaluation stream seed {args.seed}",
             ""] + markdown_table(
        ["scenario", "success rate", "avg. speed [m/s]", "avg. reward", "collision rate",
         "episode length"],
        [[name, rate(results[name], "success_rate"),
          stats.fmt(results[name]["avg_speed"], results[name]["avg_speed_ci95"]),
          stats.fmt(results[name]["avg_reward"], results[name]["avg_reward_ci95"]),
          rate(results[name], "collision_rate"),
          stats.fmt(results[name]["episode_length"], results[name]["episode_length_ci95"], 1)]
         for name in scenarios])
    lines += ["", "Rates: Wilson 95% interval in brackets; means: ± the 95% t interval over "
              "episodes."]
    table = "\n".join(lines)
    print(table)
    if overrides:  # a changed scenario: the run directory keeps only its own scenario's results
        return 0
    stem = os.path.splitext(eval_path(args.run_dir, args.k, args.policy, args.attack,
                                      args.weights))[0]
    atomic_write_text(stem + ".md", table + "\n")
    print(f"wrote {stem}.json and {stem}.md")
    return 0


def _evaluate_backends(args, scenarios, overrides, head) -> int:
    from tqdm import tqdm

    from camappo.experiments.fidelity import evaluate_backends

    episodes = args.episodes or 200
    body = []
    for name in scenarios:
        with tqdm(total=2 * episodes, desc=name, unit="episode") as bar:
            r = evaluate_backends(args.run_dir, name, args.k, episodes, args.policy, args.seed,
                                  args.attack, overrides, lambda done: bar.update(1),
                                  args.weights)
        body += [[name, m, stats.fmt(a["jax"], a["jax_ci95"]),
                  stats.fmt(a["highway_env"], a["highway_env_ci95"]),
                  f"{a['difference']:+.3f} ± {a['difference_ci95']:.3f}",
                  "yes" if a["agree"] else "NO"] for m, a in r["metrics"].items()]
    lines = [head + f"{episodes} episodes per scenario and backend, the same initial states on "
             "both", ""] + markdown_table(
        ["scenario", "metric", "jax", "highway-env", "difference (95% CI)", "agree"], body)
    lines += ["", "Rates ± half the Wilson 95% interval, means ± the 95% t interval over "
              "episodes; the two backends agree on a metric when Welch's 95% interval of the "
              "difference contains 0."]
    print("\n".join(lines))
    return 0


def _render(args) -> int:
    from camappo.experiments.render import render_run

    info = render_run(args.run_dir, args.out, args.scenario, args.k, args.seed,
                      args.policy == "greedy", args.fps, traffic=args.traffic)
    print(f"wrote {info['out']}: {info['frames']} frames of {info['size'][0]}x{info['size'][1]}, "
          f"episode ended: {info['outcome']}")
    return 0


def _reproduce(args) -> int:
    from camappo.experiments.reproduce import reproduce

    out = args.out or f"runs/{args.preset}"
    result = reproduce(args.preset, out, args.executor,
                       cpus_per_trial=getattr(args, "cpus_per_trial", None),
                       jobs=getattr(args, "jobs", 1), eval_ks=getattr(args, "eval_k", None),
                       traffic=getattr(args, "traffic", None))
    report = "summary.md" if args.preset == "traffic" else "REPORT.md"
    print(f"{result['trials']} trials, {len(result['failures'])} failed; report in {out}/{report}")
    return 1 if result["failures"] else 0


def _report(args) -> int:
    import os

    from camappo.experiments.report import report

    if not os.path.isdir(os.path.join(args.out, "trials")):
        raise ScenarioError(f"out={args.out!r} is invalid: no trials/ folder (not a reproduction)")
    report(args.out)
    return 0


def _summarize(args) -> int:
    from camappo.experiments.report import summarize

    rows = summarize(args.run_dirs, args.k, args.out, args.episodes, tuple(args.policy))
    print(f"wrote {len(rows)} per-seed rows to {args.out}/runs.json, the cells over seeds to "
          f"{args.out}/summary.json and the table to {args.out}/summary.md")
    return 0


def _fidelity(args) -> int:
    import json

    from camappo.experiments import fidelity
    from camappo.util import atomic_write_text, scenario_from_overrides

    params = scenario_from_overrides(args.overrides, args.traffic)
    print("deterministic check: same initial state, scripted AV actions, up to 100 decisions")
    det = fidelity.deterministic(params)
    print(fidelity.format_deterministic(det))
    print(f"tolerances: position {fidelity.TOL_POSITION} m, speed {fidelity.TOL_SPEED} m/s, "
          f"lane mismatch {fidelity.TOL_LANE_SHARE}, first crash {fidelity.TOL_CRASH_STEPS} "
          "decisions")
    out = {"deterministic": det}
    ok = all(r["within_tolerance"] for r in det)
    if not args.skip_statistical:
        n = args.episodes
        print(f"\nstatistical check: {n} episodes per backend and policy (paired seeds)")
        from tqdm import tqdm

        bar = tqdm(total=4 * n, desc="episodes", unit="ep", leave=False)
        stat = fidelity.statistical(params, n=n, seed=args.seed, progress=lambda _: bar.update(1))
        bar.close()
        print(fidelity.format_statistical(stat))
        out["statistical"] = stat
        ok = ok and all(r["agree"] for r in stat)
    if args.json:
        atomic_write_text(args.json, json.dumps(out, indent=2, default=float) + "\n")
        print(f"wrote {args.json}")
    print("fidelity: " + ("all within tolerance" if ok else "SOME CHECKS FAILED"))
    return 0 if ok else 1


def use_host_devices(n: int) -> None:
    """Ask XLA for ``n`` CPU devices. Must run before JAX creates its CPU backend."""
    flag = f"--xla_force_host_platform_device_count={n}"
    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} {flag}".strip()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.command == "run":
            from camappo.experiments.reproduce import main_job

            result = main_job(args.out)
            trained = ", ".join(f"{k} {v:.2f}" for k, v in result["short_success"].items())
            print(f"main job done in {result['wall_s']:.0f} s: {result['trials']} trained "
                  f"policies evaluated, {len(result['failures'])} failed; report in "
                  f"{args.out}/REPORT.md, GIF in {result['gif']}; the short training run "
                  f"({result['short']}) succeeds in {trained} of 100 episodes (a tiny budget)")
            return 1 if result["failures"] else 0
        if args.command == "simulate":
            return _simulate(args, args.episodes, args.seed, args.json)
        if args.command == "bench":
            devices = args.devices or sorted({1, os.cpu_count() or 1})
            if max(devices) > 1:
                use_host_devices(max(devices))
            from camappo.experiments import bench
            from camappo.util import scenario_from_overrides

            params = scenario_from_overrides(args.overrides, args.traffic)
            cfg = bench.BenchConfig(batches=tuple(args.batch), steps=args.steps,
                                    repeats=args.repeats, modes=tuple(args.mode),
                                    devices=tuple(devices))
            info = bench.machine_info()
            print(f"machine: {info['cpu']}, {info['cores']} cores, jax {info['jax']} "
                  f"({info['backend']})")
            print(bench.HEADER)
            result = bench.run_bench(params, cfg)
            if args.compare:
                refs = bench.references(params, steps=args.reference_steps)
                result["references"] = refs
                result["comparison"] = bench.compare_rows(result, refs)
                print()
                for name, ref in refs.items():
                    print(f"{bench.REFERENCE_LABELS[name]}, batch 1: "
                          f"{ref['steps_per_s']:.1f} policy steps/s")
                print("\n".join(markdown_table(
                    ["loop", "batch", "devices", "steps/s", *(f"x {name}" for name in refs)],
                    [[r["mode"], r["batch"], r["devices"], f"{r['steps_per_s']:,.0f}",
                      *(f"{r['ratio_to_' + name]:,.0f}" for name in refs)]
                     for r in result["comparison"]])))
            if args.json:
                bench.write_json(result, args.json)
                print(f"wrote {args.json}")
            return 0
        handlers = {"fidelity": _fidelity, "train": _train, "evaluate": _evaluate,
                    "summarize": _summarize, "render": _render, "reproduce": _reproduce,
                    "report": _report, "plan": _plan, "attack": _attack,
                    "gate": _gate}
        if args.command in handlers:
            return handlers[args.command](args)
    except ScenarioError as err:
        print(f"camappo {args.command}: error: {err}", file=sys.stderr)
        return 2
    except RuntimeError as err:  # CheckpointError and friends: a clear one-line message
        if type(err).__name__ != "CheckpointError":
            raise
        print(f"camappo {args.command}: error: {err}", file=sys.stderr)
        return 2
    return 1


if __name__ == "__main__":
    sys.exit(main())
