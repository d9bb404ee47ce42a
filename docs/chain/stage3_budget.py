"""Section 6's next lever: a stage 3 twice as long (400 joint steps instead of 200), the paper's
proportion (its stage 3 has twice stage 1's epochs, 10 against 5), with every arm's budget
following the protocol's rule: I 200 / 500 / 400, III (=SSC) continued for I's 400 stage-3
steps, III (=total) continued for I's 900 steps after stage 1.  Prints one JSON object.

    python -m ocsop_lite ablation --data DATA --out RUN3/seedS --seeds 1 --first-seed S --stream \\
        --threads 1 --resume --arms I "III (=SSC)" "III (=total)" "I (no fusion)" "I (GT boxes)" \\
        --set train.steps=200,500,400
    python docs/chain/stage3_budget.py docs/ablation/xeon_before_round15/ablation.json [BASE/seed*/ablation.json] -- \
        RUN3/seed*/ablation.json [RUN3M/seed*/ablation.json]

BASE: the shipped protocol's I and III (=SSC) for more seeds (stage3_choices.py's); RUN3M: this
budget's I, III (=SSC) and the diagnostics for those seeds.  The main block is over the seeds
that have every arm in both budgets (0-2); ``more seeds`` gives each figure over all the seeds
it has.

RUN3/seedS resumes a copy of the shipped ablation's stage 1 of seed S (the same weights: every
arm's start_sha256 is checked equal to the shipped ablation's), so I's stage 2 (500 steps, the
same streamed scenes) is the shipped one's again (checked: the detection figures after stage 2
are equal) and the two budgets differ only in what follows stage 2.  One training thread, the
stream in one worker process, as the shipped ablation's command now runs (the figures are the
same as in-process: total_budget.json's ``worker_check``).  Paired differences follow the
ablation's rule (``report_tables.paired_difference``)."""
import json
import sys

from runs import by_seed, detection, paired, scores, summary

args = sys.argv[1:]
cut = args.index("--")
base = [json.load(open(p)) for p in args[:cut]]
new = [json.load(open(p)) for p in args[cut + 1:]]


figures = scores


ARMS = ("I", "III (=SSC)", "III (=total)", "I (no fusion)", "I (GT boxes)")
B = {a: by_seed(base, a) for a in ARMS}
N = {a: by_seed(new, a) for a in ARMS}
seeds_all = sorted(N["I"])
seeds = [s for s in seeds_all if all(s in B[a] and s in N[a] for a in ARMS)]     # every arm in both budgets
assert seeds


def same_start(arms, ss):
    """The arms' start weights equal in both budgets, on the seeds of ``ss`` that have them."""
    return all(N[a][s]["start_sha256"] == B[a][s]["start_sha256"] for a in arms for s in ss if s in B[a] and s in N[a])


def same_after_stage2(ss):
    """I's detection figures after stage 2 equal in both budgets (the same stage 2)."""
    return all(detection(N["I"][s], "after_stage2") == detection(B["I"][s], "after_stage2") for s in ss)


out = {"seeds": seeds, "steps": {"shipped": base[0]["steps"], "stage 3 x2": new[0]["steps"]},
       "same_start_weights": same_start(("I", "III (=SSC)", "III (=total)"), seeds),
       "same_after_stage2": same_after_stage2(seeds), "arms": {}, "detection": {}, "paired": {}}
for a in ARMS:
    out["arms"][a] = {"shipped": summary([B[a][s] for s in seeds], figures),
                      "stage 3 x2": summary([N[a][s] for s in seeds], figures)}
    if a in ("III (=SSC)", "III (=total)", "I"):
        out["arms"][a]["train seconds, stage 3 x2"] = [N[a][s]["train_seconds"] for s in seeds]
for name, runs in (("shipped", B), ("stage 3 x2", N)):
    out["detection"][name] = {when: {k: [detection(runs["I"][s], when)[k] for s in seeds]
                                     for k in ("candidate recall", "car bev ap loose")}
                              for when in ("after_stage2", "after_stage3")}
pairs = (("I - III (=SSC)", N["I"], N["III (=SSC)"]), ("I - III (=total)", N["I"], N["III (=total)"]),
         ("I - I (no fusion)", N["I"], N["I (no fusion)"]), ("I (GT boxes) - I", N["I (GT boxes)"], N["I"]),
         ("I (stage 3 x2) - I (shipped)", N["I"], B["I"]),
         ("III (=SSC) (400) - III (=SSC) (200)", N["III (=SSC)"], B["III (=SSC)"]),
         ("III (=total) (900) - III (=total) (700)", N["III (=total)"], B["III (=total)"]))
for name, a, b in pairs:
    out["paired"][name] = paired([a[s] for s in seeds], [b[s] for s in seeds], figures)
# seeds beyond the complete ones (BASE runs with only some arms): each figure over the seeds it has
more = {"arms": {}, "paired": {}}
for a in ARMS:
    for tag, runs in (("shipped", B), ("stage 3 x2", N)):
        s_a = [s for s in seeds_all if s in runs[a]]
        if len(s_a) > len(seeds):
            more["arms"][f"{a}, {tag}"] = {"seeds": s_a, **summary([runs[a][s] for s in s_a], figures)}
for name, a, b in pairs:
    s_p = [s for s in seeds_all if s in a and s in b]
    if len(s_p) > len(seeds):
        more["paired"][name] = {"seeds": s_p, **paired([a[s] for s in s_p], [b[s] for s in s_p], figures)}
if more["arms"] or more["paired"]:
    s_c = [s for s in seeds_all if s in B["I"]]
    more["same_start_weights"] = same_start(("I", "III (=SSC)"), s_c)
    more["same_after_stage2"] = same_after_stage2(s_c)
    out["more seeds"] = more
print(json.dumps(out, indent=1))
