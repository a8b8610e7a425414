"""Every loss against a plain hand computation (float64 loops), and the paper's Proposition 1."""

import math

import pytest
import torch

from open_liv import objectives

B, D = 6, 16
GAMMA = 0.98


def cos(a, b):
    a, b = [float(x) for x in a], [float(x) for x in b]
    dot = sum(x * y for x, y in zip(a, b))
    return dot / (math.sqrt(sum(x * x for x in a)) * math.sqrt(sum(y * y for y in b)))


def V(a, b, gamma=GAMMA):
    return cos(a, b) / (1 - gamma)


def log_mean_exp(xs):
    return math.log(sum(math.exp(x) for x in xs) / len(xs))


def embeddings(n=4, seed=0):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(B, D, generator=g) for _ in range(n)]


def hand_vip(e0, et, et1, eg, gamma=GAMMA, perms=(), reward=-1.0):
    loss = (1 - gamma) * sum(-V(e0[i], eg[i], gamma) for i in range(B)) / B
    loss += log_mean_exp([V(et[i], eg[i], gamma) - gamma * V(et1[i], eg[i], gamma) - reward for i in range(B)])
    if perms:
        loss += log_mean_exp([V(et[p[i]], eg[i], gamma) - gamma * V(et1[p[i]], eg[i], gamma) - reward
                              for p in perms for i in range(B)])
    return loss


def vip_inputs(e):
    """The keywords of vip_loss from (e0, et, et1, eg), the order of `embeddings(4)` here."""
    return dict(zip(("e0", "et", "et1", "eg"), e))


def liv_inputs(e):
    """The keywords of liv_loss from embeddings in the sampler's stack order, then the text."""
    return dict(zip(("e0", "eg", "et", "et1", "etext", "text_emb"), e))


def test_losses_take_the_frame_stack_by_name_only():
    e0, eg, et, et1, etext, text = embeddings(6, seed=13)
    with pytest.raises(TypeError):
        objectives.vip_loss(e0, et, et1, eg)  # positional order differed between vip_loss and liv_loss
    with pytest.raises(TypeError):
        objectives.liv_loss(e0, eg, et, et1, etext, text)
    swapped = objectives.vip_loss(e0=e0, eg=et, et=eg, et1=et1)
    assert swapped.item() != pytest.approx(objectives.vip_loss(e0=e0, eg=eg, et=et, et1=et1).item(), abs=1e-4)


def test_vip_loss_matches_hand_computation():
    e0, et, et1, eg = embeddings()
    got = objectives.vip_loss(e0=e0, eg=eg, et=et, et1=et1, gamma=GAMMA)
    assert got.dtype == torch.float32
    assert got.item() == pytest.approx(hand_vip(e0, et, et1, eg), abs=1e-5)


@pytest.mark.parametrize("k", [1, 3])
def test_vip_loss_negatives_are_one_extra_term_over_all_permuted_pairs(k):
    e0, et, et1, eg = embeddings(seed=1)
    got = objectives.vip_loss(e0=e0, eg=eg, et=et, et1=et1, gamma=GAMMA, num_negatives=k,
                              generator=torch.Generator().manual_seed(7))
    g = torch.Generator().manual_seed(7)
    perms = [torch.randperm(B, generator=g).tolist() for _ in range(k)]
    assert got.item() == pytest.approx(hand_vip(e0, et, et1, eg, perms=perms), abs=1e-5)
    assert got.item() != pytest.approx(hand_vip(e0, et, et1, eg), abs=1e-3)
    if k > 1:  # one term over all k*B pairs, not k separate terms
        separate = hand_vip(e0, et, et1, eg) + sum(
            hand_vip(e0, et, et1, eg, perms=[p]) - hand_vip(e0, et, et1, eg) for p in perms)
        assert got.item() != pytest.approx(separate, abs=1e-3)


def test_vip_loss_generator_makes_negatives_reproducible():
    e = embeddings(seed=2)
    a = objectives.vip_loss(**vip_inputs(e), num_negatives=3, generator=torch.Generator().manual_seed(3))
    b = objectives.vip_loss(**vip_inputs(e), num_negatives=3, generator=torch.Generator().manual_seed(3))
    c = objectives.vip_loss(**vip_inputs(e), num_negatives=3, generator=torch.Generator().manual_seed(4))
    assert a.item() == b.item()
    assert a.item() != c.item()


def test_vip_loss_collapsed_embeddings_give_one():
    z = torch.ones(B, D)
    assert objectives.vip_loss(e0=z, eg=z, et=z, et1=z).item() == pytest.approx(1.0, abs=1e-5)


def test_vip_loss_is_stable_where_plain_exp_overflows():
    e0, et, et1, eg = embeddings(seed=3)
    loss = objectives.vip_loss(e0=e0, eg=eg, et=et, et1=et1, gamma=0.9999)  # V up to 1e4: exp(V) is inf in fp32
    assert torch.isfinite(loss)


def test_proposition_1_vip_on_degenerate_videos_is_infonce_plus_one():
    """DESIGN.md: every frame equals its goal g_i, one shared text goal (lang)."""
    g = torch.randn(B, D, dtype=torch.float32)
    lang = torch.randn(1, D).expand(B, D)
    vip = objectives.vip_loss(e0=g, et=g, et1=g, eg=lang, gamma=GAMMA)
    s = [cos(g[i], lang[0]) for i in range(B)]
    text_to_image_infonce = sum(-x for x in s) / B + log_mean_exp(s)
    assert vip.item() == pytest.approx(text_to_image_infonce + 1.0, abs=1e-5)


def hand_infonce(img, txt, temperature=1.0, ids=None):
    logits = [[cos(img[i], txt[j]) / temperature for j in range(B)] for i in range(B)]

    def ce(rows):
        total = 0.0
        for i, row in enumerate(rows):
            keep = [x for j, x in enumerate(row) if ids is None or j == i or ids[j] != ids[i]]
            total += -row[i] + math.log(sum(math.exp(x) for x in keep))
        return total / len(rows)

    cols = [[logits[i][j] for i in range(B)] for j in range(B)]
    return (ce(logits) + ce(cols)) / 2


def test_infonce_matches_hand_computation_without_temperature():
    img, txt = embeddings(2, seed=4)
    got = objectives.infonce_loss(img, txt)
    assert got.item() == pytest.approx(hand_infonce(img, txt), abs=1e-5)


def test_infonce_fixed_temperature():
    img, txt = embeddings(2, seed=5)
    got = objectives.infonce_loss(img, txt, temperature=0.1)
    assert got.item() == pytest.approx(hand_infonce(img, txt, temperature=0.1), abs=1e-5)


def test_infonce_learnable_temperature_gets_gradient():
    img, txt = embeddings(2, seed=6)
    log_scale = torch.tensor(math.log(10.0), requires_grad=True)
    loss = objectives.infonce_loss(img, txt, temperature=1.0 / log_scale.exp())
    assert loss.item() == pytest.approx(hand_infonce(img, txt, temperature=0.1), abs=1e-5)
    loss.backward()
    assert log_scale.grad is not None and log_scale.grad.abs() > 0


def test_infonce_masks_duplicate_captions():
    img, txt = embeddings(2, seed=7)
    texts = ["open drawer", "close drawer", "open drawer", "push", "push", "push"]
    ids = [0, 1, 0, 2, 2, 2]
    got = objectives.infonce_loss(img, txt, texts=texts, mask_duplicate_texts=True)
    assert got.item() == pytest.approx(hand_infonce(img, txt, ids=ids), abs=1e-5)
    assert got.item() != pytest.approx(hand_infonce(img, txt), abs=1e-3)
    by_ids = objectives.infonce_loss(img, txt, texts=torch.tensor(ids), mask_duplicate_texts=True)
    assert by_ids.item() == pytest.approx(got.item(), abs=1e-6)
    with pytest.raises(ValueError, match="needs the batch's texts"):
        objectives.infonce_loss(img, txt, mask_duplicate_texts=True)
    with pytest.raises(ValueError, match="one entry per sample"):
        objectives.infonce_loss(img, txt, texts=texts[:3], mask_duplicate_texts=True)


def test_infonce_rejects_bad_input():
    img, txt = embeddings(2)
    with pytest.raises(ValueError, match="temperature"):
        objectives.infonce_loss(img, txt, temperature=0.0)
    with pytest.raises(ValueError, match="one shape"):
        objectives.infonce_loss(img, txt[:3])


def test_liv_loss_is_the_weighted_sum_of_its_terms():
    e0, eg, et, et1, etext, text = embeddings(6, seed=8)
    terms = objectives.liv_loss(e0=e0, eg=eg, et=et, et1=et1, etext=etext, text_emb=text, clip_weight=0.5,
                                vision_weight=2.0, lang_weight=0.1, num_negatives=3,
                                generator=torch.Generator().manual_seed(1))
    g = torch.Generator().manual_seed(1)
    perms_image = [torch.randperm(B, generator=g).tolist() for _ in range(3)]
    perms_text = [torch.randperm(B, generator=g).tolist() for _ in range(3)]
    nce = hand_infonce(etext, text)
    vip_image = hand_vip(e0, et, et1, eg, perms=perms_image)
    vip_text = hand_vip(e0, et, et1, text, perms=perms_text)
    assert terms.infonce.item() == pytest.approx(nce, abs=1e-5)
    assert terms.vip_image.item() == pytest.approx(vip_image, abs=1e-5)
    assert terms.vip_text.item() == pytest.approx(vip_text, abs=1e-5)
    assert terms.total.item() == pytest.approx(0.5 * nce + 2.0 * vip_image + 0.1 * vip_text, abs=1e-5)
    assert set(terms.metrics()) == {"loss/total", "loss/infonce", "loss/vip_image", "loss/vip_text"}


def test_liv_loss_finetune_weights_skip_vip_text():
    e = embeddings(6, seed=9)
    terms = objectives.liv_loss(**liv_inputs(e))  # fine-tuning: 1, 1, 0
    assert terms.vip_text is None
    assert terms.total.item() == pytest.approx(terms.infonce.item() + terms.vip_image.item(), abs=1e-6)


def hand_tcn(e0, e1, e2, perms):
    def sim(a, b):
        return -math.sqrt(sum((float(x) - float(y)) ** 2 for x, y in zip(a, b)))

    total = 0.0
    for i in range(B):
        s02, s12, s01 = sim(e2[i], e0[i]), sim(e2[i], e1[i]), sim(e1[i], e0[i])
        neg0 = [sim(e0[i], e0[p0[i]]) for p0, _ in perms]
        neg2 = [sim(e2[i], e2[p2[i]]) for _, p2 in perms]
        l1 = -math.log(math.exp(s12) / (math.exp(s02) + math.exp(s12) + sum(math.exp(x) for x in neg2)))
        l2 = -math.log(math.exp(s01) / (math.exp(s01) + math.exp(s02) + sum(math.exp(x) for x in neg0)))
        total += (l1 + l2) / 2
    return total / B


def test_tcn_loss_matches_r3m_hand_computation():
    e0, e1, e2 = [0.3 * x for x in embeddings(3, seed=10)]
    got = objectives.tcn_loss(tcn0=e0, tcn1=e1, tcn2=e2, num_negatives=3, generator=torch.Generator().manual_seed(5))
    g = torch.Generator().manual_seed(5)
    perms = [(torch.randperm(B, generator=g).tolist(), torch.randperm(B, generator=g).tolist()) for _ in range(3)]
    assert got.item() == pytest.approx(hand_tcn(e0, e1, e2, perms), abs=1e-5)


def test_tcn_clip_loss_mixes_by_alpha():
    e0, e1, e2, etext, text = [0.3 * x for x in embeddings(5, seed=11)]
    terms = objectives.tcn_clip_loss(tcn0=e0, tcn1=e1, tcn2=e2, etext=etext, text_emb=text, tcn_alpha=0.1,
                                     generator=torch.Generator().manual_seed(2))
    g = torch.Generator().manual_seed(2)
    perms = [(torch.randperm(B, generator=g).tolist(), torch.randperm(B, generator=g).tolist()) for _ in range(3)]
    expected = 0.1 * hand_tcn(e0, e1, e2, perms) + 0.9 * hand_infonce(etext, text)
    assert terms.total.item() == pytest.approx(expected, abs=1e-5)
    with pytest.raises(ValueError, match="tcn_alpha"):
        objectives.tcn_clip_loss(tcn0=e0, tcn1=e1, tcn2=e2, etext=etext, text_emb=text, tcn_alpha=1.5)


def test_losses_run_in_fp32_for_bf16_inputs_and_inside_autocast():
    e = embeddings(6, seed=12)
    bf = [x.bfloat16() for x in e]
    reference = objectives.liv_loss(**liv_inputs([x.float() for x in bf]), lang_weight=1.0).total
    got = objectives.liv_loss(**liv_inputs(bf), lang_weight=1.0).total
    assert got.dtype == torch.float32
    assert got.item() == pytest.approx(reference.item(), abs=1e-6)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        inside = objectives.liv_loss(**liv_inputs(e), lang_weight=1.0).total
    outside = objectives.liv_loss(**liv_inputs(e), lang_weight=1.0).total
    assert inside.dtype == torch.float32
    assert inside.item() == pytest.approx(outside.item(), abs=1e-6)


def test_liv_loss_with_a_tcn_term_adds_tcn_weight_times_tcn():
    e0, eg, et, et1, etext, text, t0, t1, t2 = [0.3 * x for x in embeddings(9, seed=14)]
    terms = objectives.liv_loss(e0=e0, eg=eg, et=et, et1=et1, etext=etext, text_emb=text, tcn_weight=0.25,
                                tcn0=t0, tcn1=t1, tcn2=t2, generator=torch.Generator().manual_seed(6))
    g = torch.Generator().manual_seed(6)  # no VIP negatives: the TCN term draws first
    perms = [(torch.randperm(B, generator=g).tolist(), torch.randperm(B, generator=g).tolist()) for _ in range(3)]
    assert terms.tcn.item() == pytest.approx(hand_tcn(t0, t1, t2, perms), abs=1e-5)
    expected = hand_infonce(etext, text) + hand_vip(e0, et, et1, eg) + 0.25 * hand_tcn(t0, t1, t2, perms)
    assert terms.total.item() == pytest.approx(expected, abs=1e-5)
    assert "loss/tcn" in terms.metrics()
    with pytest.raises(ValueError, match="tcn0, tcn1, tcn2"):
        objectives.liv_loss(e0=e0, eg=eg, et=et, et1=et1, etext=etext, text_emb=text, tcn_weight=0.25)


def test_progress_loss_matches_hand_computation():
    e_start, e_end, text = embeddings(3, seed=21)
    texts = ["open", "close", "open", "press", "close", "press"]
    got = objectives.progress_loss(e_start=e_start, e_end=e_end, text_emb=text, texts=texts, temperature=0.1)
    total = 0.0
    for i in range(B):
        rise = [(cos(e_end[i], text[j]) - cos(e_start[i], text[j])) / 0.1 for j in range(B)]
        kept = [rise[j] for j in range(B) if j == i or texts[j] != texts[i]]  # own caption's others left out
        total += math.log(sum(math.exp(x) for x in kept)) - rise[i]
    assert got.item() == pytest.approx(total / B, abs=1e-5)
    # one caption: nothing to contrast
    alone = objectives.progress_loss(e_start=e_start, e_end=e_end, text_emb=text, texts=["open"] * B)
    assert alone.item() == 0.0
    with pytest.raises(ValueError, match="temperature must be > 0"):
        objectives.progress_loss(e_start=e_start, e_end=e_end, text_emb=text, texts=texts, temperature=0)


def test_progress_loss_rewards_the_own_texts_direction():
    # two tasks over the same two states in opposite order: only the text can say which way is progress
    a, b = torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 1.0]])
    e_start, e_end = torch.cat([a, b]), torch.cat([b, a])  # task 0 goes a -> b, task 1 goes b -> a
    right = torch.cat([b, a])  # each text points at its task's end state
    wrong = torch.cat([a, b])
    kw = dict(e_start=e_start, e_end=e_end, texts=["open", "close"])
    assert objectives.progress_loss(text_emb=right, **kw) < objectives.progress_loss(text_emb=wrong, **kw)


def test_liv_loss_with_several_transitions_per_sample_repeats_start_and_goal():
    e0, eg, etext, text, *window = embeddings(8, seed=5)  # window: frames t .. t+3 of each sample
    et, et1 = torch.cat(window[:-1]), torch.cat(window[1:])
    terms = objectives.liv_loss(e0=e0, eg=eg, et=et, et1=et1, etext=etext, text_emb=text, lang_weight=1.0)
    repeat = dict(e0=e0.repeat(3, 1), et=et, et1=et1)
    assert terms.vip_image.item() == pytest.approx(objectives.vip_loss(eg=eg.repeat(3, 1), **repeat).item(), abs=1e-6)
    assert terms.vip_text.item() == pytest.approx(objectives.vip_loss(eg=text.repeat(3, 1), **repeat).item(), abs=1e-6)
    hand = (1 - GAMMA) * sum(-V(e0[i], eg[i]) for i in range(B)) / B + log_mean_exp(
        [V(window[k][i], eg[i]) - GAMMA * V(window[k + 1][i], eg[i]) + 1 for k in range(3) for i in range(B)])
    assert terms.vip_image.item() == pytest.approx(hand, abs=1e-4)
    with pytest.raises(ValueError, match="not a multiple of the batch"):
        objectives.liv_loss(e0=e0, eg=eg, et=et[:-1], et1=et1[:-1], etext=etext, text_emb=text)
