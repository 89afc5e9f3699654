"""``report.md`` of a run: the paper's Table-1 row beside ours, Fig. 5 (A/B/C),
Fig. 3-style training curves, Fig. 4 before/after, and, on the grid world,
pictures of counterexamples before and after refinement."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from marlrefine.builders import env_from
from marlrefine.envs.base import ParamSpace
from marlrefine.errors import RunDirError
from marlrefine.explain import read_explain
from marlrefine.records import read_classified
from marlrefine.report.plots import save_figure  # noqa: E402
from marlrefine.rl.mappo import read_log  # noqa: E402
from marlrefine.rundir import read_json  # noqa: E402

# Paper Table 1 and Fig. 5 (walker / CACC / ant).
PAPER = {
    "multiwalker": {"specs": {"local": (133, 6, 0), "mutual": (12, 1, 0), "global": (11, 1, 0)},
                    "distance": "2.97 ± 1.33", "corrected": {"A": 37, "B": 83.4, "C": 100}, "steps": "45K"},
    "cacc": {"specs": {"local": (25, 0, None), "mutual": (50, 5, 0), "global": (21, 0, None)},
             "distance": "7.09 ± 0.18", "corrected": {"A": 28, "B": 63, "C": 100}, "steps": "18K"},
    "ant": {"specs": {"local": (115, 10, 0), "global": (70, 22, 10)},
            "distance": "5.093 ± 1.574", "corrected": {"A": 15, "B": 33, "C": 94.5}, "steps": "4M"},
}


def baseline_how(key: str, b: dict) -> str:
    """How a baseline policy was made, in words (from its recorded details)."""
    if key == "A":
        return (f"MAPPO from {b.get('init', 'old')} networks, penalty without β, {b['steps']} steps "
                f"(C: {b.get('steps_of_c', '?')})")
    if key == "B":
        anchor = "anchored as C" if b.get("anchor") else "no anchor (as C)"
        return f"{b.get('sub_policies', 1)} sub-policies (one per violated spec), advantage 1, no Type-2, {anchor}"
    return "ours: Type-1 (Alg. 1-2) then Type-2 (Alg. 3)"


def plot_baselines(metrics: dict, path: Path) -> Path | None:
    """Fig. 5: counterexamples corrected (%) and training steps of Policy A, B, C."""
    b = metrics.get("baselines") or {}
    if not b:
        return None
    keys = [k for k in ("A", "B", "C") if k in b]
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(8, 3.2), dpi=120)
    colors = ["tab:gray", "tab:orange", "tab:green"]
    x = np.arange(len(keys))
    rec = [b[k]["corrected_pct"] for k in keys]
    every = [b[k].get("corrected_pct_all", np.nan) for k in keys]
    a1.bar(x - 0.2, rec, 0.4, color=colors[: len(keys)], label="of the recoverable")
    a1.bar(x + 0.2, every, 0.4, color=colors[: len(keys)], alpha=0.45, hatch="//", label="of all (paper)")
    a1.set_ylabel("counterexamples corrected (%)")
    a1.set_ylim(0, 128)
    for k in range(len(keys)):
        a1.text(x[k] - 0.2, rec[k] + 2, f"{rec[k]:.0f}", ha="center", fontsize=7)
        if np.isfinite(every[k]):
            a1.text(x[k] + 0.2, every[k] + 2, f"{every[k]:.0f}", ha="center", fontsize=7)
    a1.legend(fontsize=6, loc="upper center", ncol=2, frameon=False)
    a2.bar(keys, [b[k]["steps"] for k in keys], color=colors[: len(keys)])
    a2.set_ylabel("training env steps")
    labels = {"A": "A: from scratch", "B": "B: per spec, adv = 1", "C": "C: ours"}
    for ax in (a1, a2):
        ax.set_xticks(range(len(keys)), [labels[k] for k in keys], fontsize=8)
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"{metrics['env']}: baselines (paper Fig. 5)")
    return save_figure(fig, path)


def plot_training_curves(curves: dict[str, list[dict]], path: Path, env: str) -> Path | None:
    """Fig. 3 a-c: return per training step of π_old, π_sub and π_safe (shaped where trained shaped)."""
    curves = {k: v for k, v in curves.items() if v}
    if not curves:
        return None
    fig, axes = plt.subplots(1, len(curves), figsize=(3.6 * len(curves), 3.0), dpi=120, squeeze=False)
    for ax, (name, rows) in zip(axes[0], curves.items()):
        ax.plot([r["env_steps"] for r in rows], [r["mean_return"] for r in rows], label="env return")
        if any(r["mean_shaped_return"] != r["mean_return"] for r in rows):
            ax.plot([r["env_steps"] for r in rows], [r["mean_shaped_return"] for r in rows], label="shaped return")
            ax.legend(fontsize=7)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("env steps")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("mean team return")
    fig.suptitle(f"{env}: training curves (paper Fig. 3)")
    return save_figure(fig, path)


def plot_grid_counterexamples(run: Path, path: Path) -> Path | None:
    """One Type-1 and one Type-2 counterexample on the grid, before (π_old) and after (π_safe)."""
    from marlrefine.config import load_config
    from marlrefine.rl.checkpoint import load_checkpoint
    from marlrefine.rl.rollout import ParamStarts, collect_episodes

    cfg = load_config(run / "config.toml")
    if cfg.env.id != "gridworld":
        return None
    cex = [c.to_json() for c in read_classified(run)]
    metrics = read_metrics(run)
    picks = [next((c for c in cex if c["class"] == k and c["violation_step"] > 0), None) for k in ("type1", "type2")]
    picks = [(k, c) for k, c in zip(("type1", "type2"), picks) if c is not None]
    if not picks:
        return None
    old, _, _ = load_checkpoint(metrics["policy"])
    safe, _, _ = load_checkpoint(run / "policies" / "safe")
    env = env_from(cfg, 1)
    lay = env.layout
    fig, axes = plt.subplots(len(picks), 2, figsize=(7, 3.6 * len(picks)), dpi=110, squeeze=False)
    for row, (kind, c) in enumerate(picks):
        params = np.array([[c["params"][n] for n in env.param_space.names]])
        for col, (label, pol) in enumerate((("before: π_old", old), ("after: π_safe", safe))):
            ep = collect_episodes(env, pol, ParamStarts(params, np.array([c["seed"]]), order="cycle"),
                                  np.random.default_rng(0), deterministic=True)
            ax = axes[row][col]
            img = np.ones((lay.rows, lay.cols, 3))
            img[lay.obstacle] = (0.45, 0.45, 0.45)
            img[lay.flame] = (1.0, 0.55, 0.1)
            img[lay.goal] = (0.5, 0.85, 0.5)
            ax.imshow(img, origin="upper")
            L = int(ep.lengths[0]) + 1
            for m, color in enumerate(("tab:blue", "tab:red")):
                rr = ep.signals["row"][0, :L, m] + (m - 0.5) * 0.15
                cc = ep.signals["col"][0, :L, m] + (m - 0.5) * 0.15
                ax.plot(cc, rr, "-o", color=color, ms=4, lw=2, label=f"agent {m}")
                ax.plot(cc[0], rr[0], "s", color=color, ms=9)
            ax.set_xticks(range(lay.cols))
            ax.set_yticks(range(lay.rows))
            ax.set_title(f"{c['spec']} cex {tuple(int(v) for v in c['params'].values())} ({kind})\n{label}", fontsize=8)
            ax.legend(fontsize=6, loc="upper left", bbox_to_anchor=(0.0, -0.06), ncol=2, frameon=False)
    return save_figure(fig, path)


def plot_loop(loop: dict, path: Path) -> Path | None:
    """Violating evaluations per spec in the campaign on each round's policy (π_1 = round 0's π_safe)."""
    rounds = loop.get("rounds") or []
    if not rounds:
        return None
    certificates = loop.get("certificates") or []
    fig, axes = plt.subplots(1, 2 if certificates else 1, figsize=(10 if certificates else 5.5, 3.2), dpi=120,
                             squeeze=False)
    ax = axes[0, 0]
    ks = [r["round"] for r in rounds]
    for spec in rounds[0]["found"]:
        ax.plot(ks, [r["found"][spec] for r in rounds], "-o", label=spec)
    ax.plot(ks, [r["recoverable"] for r in rounds], "k--s", label="distinct recoverable")
    ax.set_xticks(ks, [f"π_{k}" for k in ks])
    ax.set_xlabel("policy falsified (π_1: after round 0)")
    ax.set_ylabel("violating evaluations (per spec)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("the loop: fresh campaign on each refined policy")
    if certificates:  # each round's certificate: the refined policy against the one it was refined from
        ax = axes[0, 1]
        for offset, (key, colour, label) in enumerate((("start", "tab:red", "π_k (refined from)"),
                                                       ("new", "tab:green", "π_k+1 (refined)"))):
            x = np.array([c["round"] for c in certificates]) + (offset - 0.5) * 0.2
            p = np.array([c[key]["p"] for c in certificates])
            err = np.array([[c[key]["p"] - c[key]["low"], c[key]["high"] - c[key]["p"]] for c in certificates]).T
            ax.errorbar(x, p, yerr=err, fmt="o", color=colour, capsize=3, label=label)
        for c in certificates:
            if not c["kept"]:
                ax.annotate("not kept", (c["round"], c["new"]["high"]), fontsize=7, ha="center", va="bottom")
        ax.set_xticks([c["round"] for c in certificates])
        ax.set_xlabel("refinement round k")
        ax.set_ylabel("certified P(any) on the round's draws")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
        ax.set_title("round certificates (95 %)")
    return save_figure(fig, path)


def loop_lines(loop: dict, fig: Path) -> list[str]:
    """The per-round table of ``report.md``."""
    lines = ["", "## The loop: refine until a fresh search comes back empty", "",
             f"{'Clean' if loop['clean'] else 'Not clean'} after {loop['refinement_rounds']} refinement round(s) "
             f"(max_rounds {loop['max_rounds']}); final policy `{loop['final']}` = π_{loop.get('final_round')}, "
             f"the one whose campaigns found the fewest recoverable counterexamples.", "",
             "π_k is falsified by a fresh campaign; if it finds recoverable counterexamples, π_k is refined on "
             "every counterexample so far into π_k+1 (π_1 is round 0's π_safe).", "",
             "| π_k | campaign: found per spec | distinct recoverable | confirmation | "
             "refined on → π_k+1 | still failing under π_k+1 | D_v(π_old ‖ π_k+1) | return kept by π_k+1 |",
             "|---|---|---|---|---|---|---|---|"]
    for r in loop["rounds"]:
        found = ", ".join(f"{k} {v}" for k, v in r["found"].items())
        c = r.get("confirm")
        confirm = "–" if not c else f"{c['method']}: " + ", ".join(f"{k} {v}" for k, v in c["found"].items()) + \
            f" ({c['recoverable']} recoverable)"
        d = r.get("distance")
        dv = "–" if not d else f"{d['mean']:.2f} ± {d['std']:.2f}"
        kept = "–" if r.get("return_kept") is None else f"{r['return_kept']:.3f}"
        lines.append(f"| π_{r['round']} | {found} | {r['recoverable']} | {confirm} | "
                     f"{'–' if r.get('refined_on') is None else r['refined_on']} | "
                     f"{'–' if r.get('still_failing') is None else r['still_failing']} | {dv} | {kept} |")
    if loop.get("certificates"):
        lines += certificate_round_lines(loop["certificates"])
    if loop.get("unresolved"):
        lines += ["", f"Unresolved (trained on in two rounds or more, still failing under π_final): "
                      f"{len(loop['unresolved'])}: " + "; ".join(
                          f"{c['spec']} {c['params']} seed {c['seed']}" for c in loop["unresolved"][:10])]
    if plot_loop(loop, fig / "loop_rounds.png"):
        lines += ["", "![loop](figures/loop_rounds.png)"]
    return lines


def certificate_round_lines(certificates: list[dict]) -> list[str]:
    """The round certificates (``[loop] certificate_rollouts``) as a table of ``report.md``."""
    def cell(c: dict) -> str:
        return f"{100 * c['p']:.3g} % [{100 * c['low']:.3g}, {100 * c['high']:.3g}]"

    lines = ["", "Round certificates: π_old, the policy refined and the refined one on the same draws, focused on "
                 "every counterexample so far (exact on a finite space); the refined one is kept only if its "
                 "P(any) is no higher. The intervals are normal ones on the weighted indicators: with a few "
                 "failures they understate the upper end, and with none the bound is the defensive share's "
                 "-ln(0.05) / (0.2 n); whether π_final lies below π_old is the certify phase's to say.", "",
             "| round k | rollouts | method | π_old | π_k (refined from) | π_k+1 | kept | failures fed |",
             "|---|---|---|---|---|---|---|---|"]
    for c in certificates:
        lines.append(f"| {c['round']} | {c['old']['rollouts']} | {c['method']} | {cell(c['old'])} | "
                     f"{cell(c['start'])} | {cell(c['new'])} | {'yes' if c['kept'] else '**no**'} | {c['failures']} |")
    return lines


def plot_certificate(certificate: dict, path: Path) -> Path | None:
    """Per spec (and any): π_old's and π_final's violation probability with its 95 % interval."""
    if not certificate:
        return None
    names = list(next(iter(certificate.values())))
    fig, ax = plt.subplots(figsize=(5.5, 0.6 + 0.55 * len(names)), dpi=120)
    for k, (policy, colour) in enumerate((("old", "tab:red"), ("final", "tab:green"))):
        cert = certificate.get(policy)
        if not cert:
            continue
        y = np.arange(len(names)) + (0.15 if k == 0 else -0.15)
        lo, hi = np.array([cert[n]["low"] for n in names]), np.array([cert[n]["high"] for n in names])
        p = np.clip([cert[n]["p"] for n in names], lo, hi)  # stores before the estimate was clipped: p up to 1.01
        ax.errorbar(p, y, xerr=[p - lo, hi - p], fmt="o", color=colour, capsize=3,
                    label=f"π_{policy} ({cert[names[0]]['method']}, {cert[names[0]]['rollouts']} rollouts)")
    ax.set_yticks(np.arange(len(names)), [certificate_row_name(n) for n in names])
    ax.set_xlabel("P(violation), initial conditions uniform on the box (95 % interval)")
    top = max(c[n]["high"] for c in certificate.values() for n in names)
    if 0 < top < 0.05:
        ax.set_xscale("symlog", linthresh=max(top / 100, 1e-6))
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    return save_figure(fig, path)


def certificate_lines(certificate: dict, fig: Path) -> list[str]:
    """The certificate table of ``report.md``, and whether the two policies' intervals separate."""
    lines = ["", "## Certificate: how often each policy fails over the whole box", "",
             "| spec | π_old: p [95 % interval] | π_final: p [95 % interval] | intervals |", "|---|---|---|---|"]
    old, final = certificate.get("old", {}), certificate.get("final", {})
    for name in old:
        a, b = old[name], final.get(name)
        if b is None:
            continue
        if a["method"] == "exact":
            sep = "equal (exact rates)" if a["p"] == b["p"] else "differ (exact rates)"
        else:
            sep = "separate" if (lies_above(a, b) or lies_above(b, a)) else "overlap"
        lines.append(f"| {certificate_row_name(name)} | {a['p']:.4g} [{a['low']:.4g}, {a['high']:.4g}] | "
                     f"{b['p']:.4g} [{b['low']:.4g}, {b['high']:.4g}] | {sep} |")
    some, other = next(iter(old.values()), None), final.get("any")
    if some and other and (some["method"], some["rollouts"]) != (other["method"], other["rollouts"]):
        lines += ["", f"π_old: method `{some['method']}`, {some['rollouts']:,} rollouts ({some['estimated_from']:,} "
                      f"in the estimate); π_final: method `{other['method']}`, {other['rollouts']:,} rollouts."]
    elif some:
        lines += ["", f"Method `{some['method']}`, {some['rollouts']} rollouts per policy "
                      f"({some['estimated_from']} in the estimate). Overlapping intervals mean these rollouts "
                      "cannot tell the two policies apart on that spec: more samples would be needed."]
    if "floor" in old:
        lines += ["", f"The {FLOOR_LABEL} row is {FLOOR_TEXT}."]
    if (seq := final.get("sequential")) is not None:
        how = sequential_text(seq, final["any"]["rollouts"])
        lines += ["", f"π_final was certified in uniform stages (`[certify] max_rollouts`) until its interval lay "
                      f"below π_old's lower end, {how}: its intervals are at that level, so that stopping at the "
                      "first look that separates keeps the 95 % guarantee."]
    if plot_certificate(certificate, fig / "certificate.png"):
        lines += ["", "![certificate](figures/certificate.png)"]
    return lines


def plot_failure_modes(run: Path, spec: str, rules: list[dict], space: ParamSpace, path: Path) -> Path | None:
    """The campaign's evaluations of ``spec`` on the two parameters its rules constrain most
    (violations in red), with each rule's box drawn over them (paper Fig. 4, two axes)."""
    from matplotlib.patches import Rectangle

    from marlrefine.falsify.store import read_records
    from marlrefine.records import params_array

    names, low, high = space.names, space.low, space.high
    pad = np.where(space.integer, 0.45, 0.0)  # an integer box [2, 4] covers the points 2, 3 and 4
    store = run / "falsify" / f"{spec}.jsonl"
    if not rules or not store.exists() or len(names) < 2:
        return None
    records = read_records(store)
    if not records:
        return None
    used = [n for r in rules for n in r["bounds"]]
    axes = sorted(names, key=lambda n: (-used.count(n), names.index(n)))[:2]
    ix, iy = names.index(axes[0]), names.index(axes[1])
    params, _ = params_array(records, names)
    bad = np.array([bool(r["violated"]) for r in records])
    boxes = []
    for r in rules:
        (x0, x1), (y0, y1) = (r["bounds"].get(axes[i], (low[j], high[j])) for i, j in ((0, ix), (1, iy)))
        boxes.append((x0 - pad[ix], x1 + pad[ix], y0 - pad[iy], y1 + pad[iy]))
    full = (low[ix] - 2 * pad[ix], high[ix] + 2 * pad[ix], low[iy] - 2 * pad[iy], high[iy] + 2 * pad[iy])
    # a second panel zoomed on the boxes when they are small beside the whole box
    bx0, bx1 = min(b[0] for b in boxes), max(b[1] for b in boxes)
    by0, by1 = min(b[2] for b in boxes), max(b[3] for b in boxes)
    small = (bx1 - bx0) < 0.2 * (full[1] - full[0]) or (by1 - by0) < 0.2 * (full[3] - full[2])
    views = [full]
    if small:
        mx, my = max(bx1 - bx0, 1e-9), max(by1 - by0, 1e-9)
        views.append((max(full[0], bx0 - mx), min(full[1], bx1 + mx), max(full[2], by0 - my), min(full[3], by1 + my)))
    fig, panels = plt.subplots(1, len(views), figsize=(5.5 * len(views), 4.5), dpi=110, squeeze=False)
    for ax, (vx0, vx1, vy0, vy1) in zip(panels[0], views, strict=True):
        ax.scatter(params[~bad, ix], params[~bad, iy], s=8, c="0.7", label="satisfied")
        ax.scatter(params[bad, ix], params[bad, iy], s=10, c="tab:red", label="violated")
        for k, (r, (x0, x1, y0, y1)) in enumerate(zip(rules, boxes, strict=True)):
            ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, lw=1.8, color=f"C{k}",
                                   label=f"rule {k + 1}: precision {r['precision'] or 0:.2f}"))
        ax.set_xlim(vx0, vx1)
        ax.set_ylim(vy0, vy1)
        ax.set(xlabel=axes[0], ylabel=axes[1])
    panels[0][0].set_title(f"{spec}: failure modes over the campaign's evaluations", fontsize=10)
    if small:
        panels[0][1].set_title("zoomed on the rules' boxes", fontsize=10)
    panels[0][-1].legend(fontsize=7, loc="best")
    return save_figure(fig, path)


def failure_mode_lines(run: Path, explain: dict, space: ParamSpace, fig: Path) -> list[str]:
    """The report's section of ``marlrefine explain``: each spec's rules, and the picture."""
    def pct(x: float | None) -> str:
        return "–" if x is None else f"{100 * x:.3g} %"

    lines = ["", "## Failure modes (`marlrefine explain`)", "",
             "Where each spec fails, as boxes of the parameter space fitted by a depth-3 decision tree on the "
             "campaign's (and the certificate's) evaluations. Precision and recall are on held-back evaluations; "
             "the rates are π_old's and π_final's failures inside each box, with 95 % intervals.", "",
             "| rule | volume | of failures | precision | recall | π_old | π_final |", "|---|---|---|---|---|---|---|"]
    for spec, s in explain["specs"].items():
        for r in s["rules"]:
            rates = [f"{pct(r['rates'][k]['p'])} [{pct(r['rates'][k]['low'])}, {pct(r['rates'][k]['high'])}]"
                     if k in r["rates"] else "–" for k in ("old", "final")]
            lines.append(f"| {r['rule']} | {pct(r['volume'])} | {pct(r['failures_share'])} | {pct(r['precision'])} | "
                         f"{pct(r['recall'])} | {rates[0]} | {rates[1]} |")
        if not s["rules"]:
            lines.append(f"| {spec}: {'no failure' if not s['failures'] else 'no rule found'} | | | | | | |")
    for spec, s in explain["specs"].items():
        picture = plot_failure_modes(run, spec, s["rules"], space, fig / f"explain_{spec}.png")
        if picture is not None:
            lines += ["", f"![{spec} failure modes](figures/explain_{spec}.png)"]
    return lines


COST_NAMES = {"falsify": "falsification (π_old)", "pi_sub": "Type-1 π_sub (Alg. 1)", "alg2": "Type-1 update (Alg. 2)",
              "type2": "Type-2 (Alg. 3)", "checks": "replays, anchors and checks around them",
              "baseline_A": "baseline A", "baseline_B": "baseline B",
              "measure": "D_v and returns", "campaign": "campaign on the refined policy",
              "confirmation": "confirmation campaign", "round_certificate": "round certificate (π_old, π_k, π_k+1)",
              "replays": "replays", "certify": "certificate"}


def cost_lines(cost: dict | None, seconds: dict) -> list[str]:
    """The report's "Where the time went": seconds and env steps per phase of every round."""
    if not cost:  # a run made before costs were recorded
        return ["", "## Time (s)", "", "| phase | seconds |", "|---|---|"] + [f"| {k} | {v:.1f} |"
                                                                            for k, v in seconds.items()]
    lines = ["", "## Where the time went", "", "| round | phase | seconds | env steps |", "|---|---|---|---|"]
    for r in cost["rounds"]:
        for name, p in r["phases"].items():
            steps = "–" if p["env_steps"] is None else f"{p['env_steps']:,}"
            secs = "–" if p["seconds"] is None else f"{p['seconds']:.1f}"
            lines.append(f"| {r['round']} | {COST_NAMES.get(name, name)}{sub_checks_text(p)} | {secs} | {steps} |")
    for name, p in cost["run"].items():
        lines.append(f"| – | {COST_NAMES.get(name, name)} | {p['seconds']:.1f} | – |")
    t = cost["total"]
    per_round = ", ".join(f"{s:,}" for s in t["refinement_env_steps"])
    lines += [f"| **total** | | **{t['seconds']:.1f}** | **{t['env_steps']:,}** (counted) |", "",
              f"Refinement env steps (π_sub + Alg. 2 + Type-2) per round: {per_round}. D_v, the replays and the "
              "certificate's rollouts are not counted in env steps."]
    return lines


def sub_checks_text(phase: dict) -> str:
    """π_sub's iterations and its checks (``[refine] sub_check_every``) for the cost table: how
    many of the checked starts it still failed at each, e.g. " (50 iterations; failing at its
    checks, of 21: 9 → 4 → 3 → 3 → 2)", or only its iterations without checks (or in a run
    recorded before them); "" for any other phase."""
    if "iterations" not in phase:
        return ""
    n = phase["iterations"]
    iterations = f"{n} iteration{'' if n == 1 else 's'}"
    if not (checks := phase.get("checks")):
        return f" ({iterations})"
    return f" ({iterations}; failing at its checks, of {checks['starts']}: " + " → ".join(map(str, checks["failing"])) + ")"


def figures_text(p: dict, name: str) -> str:
    """One line of a refined policy's figures (``metrics.json``'s ``final`` or ``first_pass``)."""
    d, kept = p["distance"], p["return_kept"]
    norm = d.get("normalised")
    norm_text = "" if not norm else f", normalised {norm['mean']:.4f} ± {norm['std']:.4f}"
    new = "–" if p.get("return_new") is None else f"{p['return_new']:.3f}"
    text = (f"D_v(π_old ‖ {name}) = {d['mean']:.3f} ± {d['std']:.3f} (Eq. 7{norm_text}; n = {d['n']}); nominal "
            f"return kept {'–' if kept is None else f'{kept:.3f}'} ({new} / {p['return_old']:.3f})")
    cert = (p.get("certificate") or {}).get("any")
    if cert:
        text += f"; certified P(any spec fails) {cert['p']:.4g} [{cert['low']:.4g}, {cert['high']:.4g}]"
        if (seq := (p.get("certificate") or {}).get("sequential")) is not None:
            text += f" ({sequential_text(seq, cert['rollouts'])})"
    return text + "."


FLOOR_LABEL = "floor: fails at s_0"  # the certificate's "floor" row: no policy goes below it
FLOOR_TEXT = ("the share of the box where a spec already fails at the initial state: no policy can go below it "
              "(the same for every policy, up to its draws)")


def certificate_row_name(name: str) -> str:
    """How a certificate row is labelled in tables and plots (the floor says what it is)."""
    return FLOOR_LABEL if name == "floor" else name


def lies_above(b: dict, a: dict) -> bool:
    """Whether estimate ``b``'s 95 % interval lies wholly above ``a``'s."""
    return bool(b["low"] > a["high"])


def worse_than_old_text(certificate: dict | None) -> str | None:
    """A warning when the certificate shows π_final failing more often than π_old: an exact rate
    above π_old's, or an interval wholly above π_old's (None otherwise; the report's and the CLI's)."""
    old, final = (certificate or {}).get("old") or {}, (certificate or {}).get("final") or {}
    worse = []
    for name, a in old.items():
        b = final.get(name)
        if name == "floor" or not isinstance(a, dict) or not isinstance(b, dict) or "p" not in a or "p" not in b:
            continue  # the floor is the box's, not the policy's
        if (b["p"] > a["p"]) if a["method"] == "exact" else lies_above(b, a):
            worse.append(f"{name} {a['p']:.4g} → {b['p']:.4g}")
    if not worse:
        return None
    return ("WARNING: π_final is certified to fail more often than π_old (" + "; ".join(worse)
            + "): π_old is the safer policy on these specs; do not deploy π_final in its place.")


def sequential_text(seq: dict, rollouts: int) -> str:
    """Which way a sequential certificate (:class:`marlrefine.certify.campaign.Sequential`) ended
    (the report's and ``marlrefine certify``'s line)."""
    if seq["stopped"] == "separated":
        return (f"sequential: separated, P(any)'s upper bound below {seq['below']:.4g} after {rollouts:,} "
                f"rollouts, {seq['stages']} of {seq['looks']} looks at level {seq['level']:.4g}")
    return (f"sequential: not separated, P(any)'s upper bound not below {seq['below']:.4g} after all "
            f"{rollouts:,} rollouts, {seq['looks']} looks at level {seq['level']:.4g}")


def classes_text(classes: dict | None) -> str:
    return "–" if not classes else ", ".join(f"{k} {v}" for k, v in classes.items())


def read_metrics(run: Path) -> dict:
    """``run/metrics.json``, or a one-line error saying how to rewrite it."""
    fix = f"rerun `marlrefine run` (or `refine`) on '{run}' to rewrite it"
    path = run / "metrics.json"
    if not path.exists():
        raise RunDirError(f"'{run}' has no metrics.json: the run has not finished; {fix}")
    metrics = read_json(path, fix)
    if not isinstance(metrics, dict) or any(k not in metrics for k in ("env", "policy", "final", "first_pass")):
        raise RunDirError(f"'{path}' is damaged or from an older marlrefine (no π_final figures); {fix}")
    return metrics


def write_report(run: str | Path) -> Path:
    run = Path(run)
    metrics = read_metrics(run)
    fig = run / "figures"
    fig.mkdir(exist_ok=True)
    env = metrics["env"]
    final, first = metrics["final"], metrics["first_pass"]
    lines = [f"# marlrefine report: {env}", "",
             f"## π_final = π_{final['index']} (`{final['policy']}`, after {final['index']} refinement round(s))", "",
             figures_text(final, "π_final"), "",
             f"Classes of the counterexamples it was refined on: {classes_text(final['classes'])}."]
    if (warning := worse_than_old_text(metrics.get("certificate"))) is not None:
        lines += ["", f"**{warning}**"]
    lines += ["", "## First pass: the first campaign and round 0, π_old → π_1 (paper Table 1)", "",
              "| spec | found | distinct | after T1 | after T2 | irrecoverable | retest of π_1 found (recoverable) |",
              "|---|---|---|---|---|---|---|"]
    for name, s in first["specs"].items():
        lines.append(f"| {name} | {s['found']} | {s['distinct']} | {s['after_type1']} | {s['after_type2']} | "
                     f"{s['irrecoverable']} | {s['retest_found']} ({s['retest_recoverable']}) of "
                     f"{s['retest_evaluations']} |")
    fallbacks = {name: s["bo_fallbacks"] for name, s in first["specs"].items() if s.get("bo_fallbacks")}
    if fallbacks:
        lines += ["", "BO's GP fit failed numerically in " + ", ".join(f"{n} batch(es) of {k}" for k, n in
                                                                    fallbacks.items())
                  + " (a space-filling proposal was evaluated instead; records marked `fallback` in the store)."]
    steps = first["steps"]
    lines += ["", f"π_1 (`{first['policy']}`): {figures_text(first, 'π_1')[:-1]}; refinement steps: sub "
                  f"{steps['sub']}, update {steps['update']}, type-2 {steps['type2']}.",
              "", f"Classes under π_1: {classes_text(first['classes'])}."]
    if env in PAPER:
        p = PAPER[env]
        lines += ["", "Paper (Table 1): " + "; ".join(f"{k} {v[0]} / {v[1]} / {'–' if v[2] is None else v[2]}"
                                                       for k, v in p["specs"].items())
                  + f"; D_v {p['distance']}; steps {p['steps']}; corrected A/B/C "
                  + " / ".join(str(p["corrected"][k]) for k in "ABC") + " %."]
    else:
        lines += ["", "(The paper reports no numbers for this environment.)"]
    if (metrics.get("loop") or {}).get("rounds"):
        lines += loop_lines(metrics["loop"], fig)
    if metrics.get("certificate"):
        lines += certificate_lines(metrics["certificate"], fig)
    explain = read_explain(run)
    if explain is not None:
        from marlrefine.config import load_config

        lines += failure_mode_lines(run, explain, load_config(run / "config.toml").probe_env.param_space, fig)
    if metrics.get("baselines"):
        lines += ["", "## Baselines (paper Fig. 5)", "",
                  "| policy | how | corrected, of the recoverable (%) | corrected, of all (%, the paper's basis) | "
                  "steps | seconds |", "|---|---|---|---|---|---|"]
        for k, b in metrics["baselines"].items():
            all_pct = b.get("corrected_pct_all")
            lines.append(f"| {k} | {baseline_how(k, b)} | {b['corrected_pct']:.1f} | "
                         f"{'–' if all_pct is None else f'{all_pct:.1f}'} | {b['steps']} | {b['seconds']:.1f} |")
        if plot_baselines(metrics, fig / "baselines.png"):
            lines += ["", "![baselines](figures/baselines.png)"]
    old_log = Path(metrics["policy"]) / "train_log.csv"
    curves = {"π_old (MAPPO)": read_log(old_log), "π_sub (Type-1)": read_log(run / "logs" / "sub.csv"),
              "π_safe (Type-2)": read_log(run / "logs" / "type2.csv")}
    if plot_training_curves(curves, fig / "training_curves.png", env):
        lines += ["", "## Training (paper Fig. 3)", "", "![training](figures/training_curves.png)"]
    lines += ["", "## Falsification before and after (paper Fig. 4)", ""]
    for name in first["specs"]:
        for label, p in (("π_old", Path("figures") / f"falsify_{name}.png"),
                         ("π_safe retest", Path("retest") / "figures" / f"falsify_{name}.png")):
            if (run / p).exists():
                lines.append(f"![{name} {label}]({p.as_posix()})")
    if env == "gridworld" and plot_grid_counterexamples(run, fig / "grid_counterexamples.png"):
        lines += ["", "## Counterexamples before and after", "", "![grid](figures/grid_counterexamples.png)"]
    if metrics.get("replays"):
        lines += ["", "## Replays: π_old (left) and π_final (right) from the same counterexample (paper Fig. 3 e-h)", ""]
        for r in metrics["replays"]:
            p = ", ".join(f"{k} {v:.3g}" for k, v in r["params"].items())
            what = "unresolved after the loop" if r.get("unresolved") else r["class"]
            lines += [f"**{r['spec']}** ({what}; {p}; seed {r['seed']})", "", f"![{r['spec']}]({r['path']})", ""]
    lines += cost_lines(metrics.get("cost"), metrics["seconds"])
    (run / "report.md").write_text("\n".join(lines) + "\n")
    return run / "report.md"
