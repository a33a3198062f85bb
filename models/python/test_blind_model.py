"""Checks of the AR head's decodes in blind_model: ARHead.forward, the batched greedy decode,
the teacher-forced decode and the scheduled-sampling decode train.py uses, with and without
the anchor inputs (train.py --anchor-input), under both curvature rules (blind_model.CURVATURE_DECODES),
and the "expected" rule against a float64 computation. Run from the repository root:

    models/python/.venv/bin/python models/python/test_blind_model.py

Exits non-zero with the failed check's message.
"""

from __future__ import annotations

import sys

import torch

import blind_model as bm


def check(cond: bool, what: str) -> None:
    if not cond:
        raise SystemExit(f"FAILED: {what}")


def random_anchor_head(seed: int, decode: str) -> bm.ARHead:
    """A random-init head with anchor inputs, every one of them in use."""
    torch.manual_seed(seed)
    ar = bm.ARHead(anchor_input=True, curvature_decode=decode).eval()
    with torch.no_grad():
        ar.anchor_y.normal_()
        ar.gru.weight_ih[:, 4 * bm.D_MODEL :].normal_(0.0, 0.5)
        for lin in (ar.mode_head, ar.speed_head, ar.curv_head):
            lin.weight.mul_(bm.AR_INIT_GAIN)
            lin.bias.mul_(bm.AR_INIT_GAIN)
    return ar


@torch.no_grad()
def decodes_agree(ar: bm.ARHead, tokens: torch.Tensor, label: str) -> None:
    """forward = ar_greedy_batched; fed its own greedy bins as the ground truth, the
    teacher-forced decode picks them again, and the scheduled-sampling decode (whatever it
    feeds, the same bins) gives the same logits."""
    mode_prob, sb, cb = ar(tokens)
    mp2, sb2, cb2 = bm.ar_greedy_batched(ar, tokens)
    check(torch.equal(sb, sb2) and torch.equal(cb, cb2), f"{label}: forward vs ar_greedy_batched bins")
    check(torch.allclose(mode_prob, mp2), f"{label}: forward vs ar_greedy_batched mode_prob")
    ctx, logits = bm.ar_context(ar, tokens)
    idx = torch.topk(torch.softmax(logits, -1), bm.K).indices
    for r in range(bm.K):
        modes = idx[:, r : r + 1]
        sl, cl = bm.ar_teacher_forced(ar, ctx, modes, sb[0, r : r + 1], cb[0, r : r + 1])
        check(torch.equal(sl.argmax(-1)[0, 0], sb[0, r]), f"{label}: teacher-forced speed bins, mode rank {r}")
        picked = bm.curvature_choice(ar.curvature_decode, cl)[0, 0]
        check(torch.equal(picked, cb[0, r]), f"{label}: teacher-forced curvature bins, mode rank {r}")
        gen = torch.Generator().manual_seed(r)
        sl2, cl2 = bm.ar_own_inputs(ar, ctx, modes, sb[0, r : r + 1], cb[0, r : r + 1], 0.5, gen)
        err = max(float((sl2 - sl).abs().max()), float((cl2 - cl).abs().max()))
        check(err < 1e-4, f"{label}: scheduled-sampling vs teacher-forced logits differ by {err:.2e}, mode rank {r}")


@torch.no_grad()
def zero_anchor_weights_change_nothing(tokens: torch.Tensor) -> None:
    """A head turned into an anchor-input one as build_models does for a checkpoint without
    them (zero GRU weights for the new inputs) decodes exactly as before, whatever the
    anchors."""
    torch.manual_seed(3)
    base = bm.ARHead().eval()
    with_anchor = bm.ARHead(anchor_input=True).eval()
    sd = base.state_dict()
    w = sd["gru.weight_ih"]
    sd["gru.weight_ih"] = torch.cat((w, torch.zeros(w.shape[0], bm.ANCHOR_FEATURES)), dim=1)
    sd["anchor_y"] = torch.randn(base.modes, bm.STEPS)
    with_anchor.load_state_dict(sd)
    for a, b in zip(base(tokens), with_anchor(tokens)):
        check(torch.equal(a, b), "zero anchor weights: outputs differ from the head without anchor inputs")


def expected_rule_picks_the_nearest_centre() -> None:
    """The "expected" rule against a direct computation in float64, on random logits and on
    logits that put all the mass on one bin (the rule then picks that bin)."""
    centers = torch.tensor(bm.curvature_bin_centers(), dtype=torch.float64)
    torch.manual_seed(5)
    logits = torch.randn(200, bm.N_CURV_BINS) * 3.0
    e = (torch.softmax(logits.double(), -1) * centers).sum(-1)
    want = (centers[None, :] - e[:, None]).abs().argmin(-1)
    got = bm.curvature_choice("expected", logits)
    # Away from ties the float32 graph and the float64 reference agree.
    far = torch.tensor([bm.curvature_margin("expected", row) > 1e-6 for row in logits])
    check(bool(far.any()), "expected rule: no row away from a tie")
    check(torch.equal(got[far], want[far]), "expected rule: a bin other than the one nearest the expected curvature")
    one_hot = torch.full((bm.N_CURV_BINS, bm.N_CURV_BINS), -50.0).fill_diagonal_(50.0)
    check(torch.equal(bm.curvature_choice("expected", one_hot), torch.arange(bm.N_CURV_BINS)),
          "expected rule: all the mass on one bin does not pick that bin")


def main() -> int:
    torch.manual_seed(0)
    tokens = [torch.randn(1, 37, bm.D_MODEL) for _ in range(3)]
    for decode in bm.CURVATURE_DECODES:
        plain = bm.build_models(0, curvature_decode=decode)["ar_head"]
        for i, t in enumerate(tokens):
            decodes_agree(plain, t, f"{decode} decode, head without anchor inputs, tokens {i}")
            decodes_agree(random_anchor_head(i, decode), t, f"{decode} decode, head with anchor inputs, tokens {i}")
    for t in tokens:
        zero_anchor_weights_change_nothing(t)
    expected_rule_picks_the_nearest_centre()
    print("blind_model AR decodes (argmax and expected curvature rules): all checks passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
