"""Offline text encoders compared before any training: encoding cost, and whether a held-out paraphrase lands
nearest its own task (JSON on stdout).

    python benchmarks/text_encoders.py [--encoders minilm,mpnet] [--suites metaworld-mt10,metaworld-mt50,...]
                                       [--rephrase 8] [--repeats 3]

Per encoder (`dit_policy.models.text_models`; one not installed is reported with its error, not run):
parameters, token width, load seconds and the cost of encoding every instruction of the chosen suites once
(ms per instruction, batch of all of them, best of `--repeats`, one thread). Training caches each instruction's
encoding (`TextEncoder`), so this is paid once per unique string; it matters for rephrasing and for new
instructions at evaluation.

Per encoder and suite, a nearest-neighbour probe on sentence embeddings (the masked mean of the token
embeddings, L2-normalized: the encoder's own sentence embedding): each held-out paraphrase of each task is
matched to the nearest of the suite's training phrasings, and `heldout_top1` is the share whose nearest
phrasing belongs to its own task; `margin` is the mean of (cosine to the nearest own-task phrasing - cosine to
the nearest other-task phrasing). `with_rephrase` repeats it with the references widened by `--rephrase`
training-time rewrites per phrasing (`data.rephrase`; none of them is an evaluation phrasing). The trunk
cross-attends to the token embeddings, not this pooled vector, so this is a proxy for how far apart an encoder
keeps the tasks' wordings; the policy-level figure is a training run's held-out success.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

from dit_policy.data.rephrase import Rephraser  # noqa: E402
from dit_policy.eval.suites import evaluation_phrasings, get_suite  # noqa: E402
from dit_policy.models.encoders import TextEncoder, sentence_embedding  # noqa: E402

DEFAULT_SUITES = "metaworld-mt10,metaworld-mt50,libero-object,libero-spatial,ogbench-scene"


@torch.no_grad()
def sentence_embeddings(encoder: TextEncoder, texts: list[str]) -> torch.Tensor:
    """texts [N] -> (N, Dt) masked-mean token embeddings, L2-normalized (fresh: the encoder's cache unused)."""
    enc = encoder.tokenizer(texts, padding=True, truncation=True, max_length=encoder.max_tokens, return_tensors="pt")
    tokens = encoder.model(**enc).last_hidden_state.float()  # (N, L, Dt)
    return sentence_embedding(tokens, enc["attention_mask"].bool())  # (N, Dt)


def probe(encoder: TextEncoder, references: dict[str, list[str]], heldout: dict[str, list[str]]) -> dict:
    """Nearest-reference task of every held-out phrasing: top-1 share and mean own-minus-other cosine margin."""
    ref_texts = [t for texts in references.values() for t in texts]
    ref_task = [task for task, texts in references.items() for _ in texts]
    queries = [(task, t) for task, texts in heldout.items() for t in texts]
    if not queries:
        return {"queries": 0}
    sims = sentence_embeddings(encoder, [t for _, t in queries]) @ sentence_embeddings(encoder, ref_texts).T  # (Q, R)
    hits, margins = 0, []
    for i, (task, _) in enumerate(queries):
        own = torch.tensor([r == task for r in ref_task])
        best_own, best_other = float(sims[i, own].max()), float(sims[i, ~own].max())
        hits += best_own > best_other
        margins.append(best_own - best_other)
    return {"queries": len(queries), "references": len(ref_texts), "heldout_top1": round(hits / len(queries), 3),
            "margin": round(sum(margins) / len(margins), 4)}


def encode_cost(encoder: TextEncoder, texts: list[str], repeats: int) -> float:
    """Best-of-`repeats` ms per instruction of encoding `texts` in one batch."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        sentence_embeddings(encoder, texts)
        best = min(best, time.perf_counter() - t0)
    return round(1000 * best / len(texts), 3)


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--encoders", default="minilm,mpnet")
    p.add_argument("--suites", default=DEFAULT_SUITES)
    p.add_argument("--rephrase", type=int, default=8, help="training-time rewrites per phrasing (0 = skip)")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    suites = {name: get_suite(name) for name in args.suites.split(",") if name}
    phrasings = {name: {t: s.instructions(t) for t in s.tasks()} for name, s in suites.items()}  # task -> (train, held)
    rephraser = Rephraser(args.rephrase, exclude=evaluation_phrasings()) if args.rephrase else None
    everything = sorted({t for tasks in phrasings.values() for pair in tasks.values() for ts in pair for t in ts})
    out: dict = {"suites": list(suites), "instructions": len(everything), "rephrase": args.rephrase, "threads": 1,
                 "encoders": {}}
    for name in [e for e in args.encoders.split(",") if e]:
        t0 = time.perf_counter()
        try:
            encoder = TextEncoder(name)
        except OSError as err:
            out["encoders"][name] = {"error": str(err)}
            continue
        row = {"load_s": round(time.perf_counter() - t0, 2), "dim": encoder.dim,
               "params_m": round(sum(p.numel() for p in encoder.model.parameters()) / 1e6, 1),
               "encode_ms_per_instruction": encode_cost(encoder, everything, args.repeats), "suites": {}}
        for suite, tasks in phrasings.items():
            train = {t: list(pair[0]) for t, pair in tasks.items()}
            held = {t: list(pair[1]) for t, pair in tasks.items()}
            result = probe(encoder, train, held)
            if rephraser is not None:
                wide = {t: sorted({o for text in texts for o in rephraser.options(text)}) for t, texts in train.items()}
                result["with_rephrase"] = probe(encoder, wide, held)
            row["suites"][suite] = result
        out["encoders"][name] = row
    print(json.dumps(out, indent=2))
    return out


if __name__ == "__main__":
    main()
