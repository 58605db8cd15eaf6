"""MACE on the tiny scene with K = 2: partition, gate, ALF-LB, joint training, Poker, map round trip."""
from __future__ import annotations

import json
import logging
import re
import subprocess
import sys

import numpy as np
import pytest
import torch

from mace_engine.model.gate import Gate, GateConfig, embed, gate_from_state_dict
from mace_engine.train.balance import BalanceConfig, Balancer, gumbel_weights
from mace_engine.train.gate_training import GateTrainConfig
from mace_engine.train.partition import auto_experts, nearest_camera, partition_cameras, region_frames


def mace(*args, timeout=1800):
    r = subprocess.run([sys.executable, "-m", "mace_engine", "--progress", "none", *map(str, args)],
                       capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


@pytest.fixture(scope="module")
def k2_map(tiny_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("mace") / "k2.mace"
    # Batch 1280 and width 256: these tests check routing and formats, not accuracy, and a float32 step of
    # 5120 cells at width 512 takes ~1 s on 2 AVX2 cores. The gate trains 600 steps, not 1800 (its two
    # trainings were half the map's time): 76 s on 2 AVX2 cores instead of 116, the training images still 100 %
    # routed to their best expert, 97.5 % to their cluster (95.6 % at 1800). With the targets in rounds
    # (session 59) the map takes 58 s, the gate's two fits 13 s of it.
    # No gate memory (--gate-knn 0): these tests check the MLP's routing and formats; the memory's own path is
    # tested on its own map and on the bench's default one.
    mace("map", tiny_scene, "-o", out, "--experts", "2", "--iterations", "400", "--buffer", "150000", "--batch", "1280",
         "--width", "256", "--gate-iterations", "600", "--shared-start", "0.5", "--gate-knn", "0")
    return out


def test_partition_covers_every_frame(tiny_scene):
    from mace_engine.data import load_capture

    pos = load_capture(tiny_scene).camera_centers("train")
    labels, centres = partition_cameras(pos, 2)
    assert labels.shape == (len(pos),) and set(labels.tolist()) == {0, 1} and centres.shape == (2, 3)
    d = ((pos[:, None] - centres[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(labels, d.argmin(axis=1))  # every camera in its nearest region
    assert auto_experts(np.array([[0, 0, 0], [100.0, 100.0, 0]])) == 4
    assert auto_experts(pos) == 1  # 28 m of one street: one expert is enough


def test_nearest_camera_gives_index_and_distance():
    """Three cameras on the x axis; a point between two goes to the closer, with its distance in metres."""
    cams_M3 = np.array([[0.0, 0, 0], [10, 0, 0], [20, 0, 0]])
    idx_N, dist_N = nearest_camera(cams_M3, np.array([[4.0, 3, 0], [16, 0, 0], [25, 0, 0]]))
    np.testing.assert_array_equal(idx_N, [0, 2, 2])
    np.testing.assert_allclose(dist_N, [5.0, 4.0, 5.0])


def test_region_overlap_adds_only_frames_near_the_border():
    """Cameras on a line at x = 0..9, region centres at 2 and 7 (border at 4.5): overlap 0 gives the
    regions; 0.5 adds the frames within 1.5x their own centre's distance of the other centre (x = 4 to the
    right region: 3 <= 1.5 x 2; x = 5 to the left: 3 <= 1.5 x 2); 3 and 6 stay out (4 > 1.5 x 1)."""
    pos = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], axis=1)
    labels = (pos[:, 0] > 4.5).astype(np.int64)
    centres = np.array([[2.0, 0, 0], [7.0, 0, 0]])
    left, right = region_frames(pos, labels, centres, 0.0)
    assert left.tolist() == [0, 1, 2, 3, 4] and right.tolist() == [5, 6, 7, 8, 9]
    left, right = region_frames(pos, labels, centres, 0.5)
    assert left.tolist() == [0, 1, 2, 3, 4, 5] and right.tolist() == [4, 5, 6, 7, 8, 9]
    left, right = region_frames(pos, labels, centres, 100.0)  # a wide margin: all but a frame on a centre
    assert left.tolist() == [0, 1, 2, 3, 4, 5, 6, 8, 9] and right.tolist() == [0, 1, 3, 4, 5, 6, 7, 8, 9]
    stale = labels.copy()
    stale[5] = 0  # k-means stopped before its labels matched its centres: overlap 0 still gives the labels
    left, right = region_frames(pos, stale, centres, 0.0)
    assert left.tolist() == [0, 1, 2, 3, 4, 5] and right.tolist() == [6, 7, 8, 9]


def test_alf_lb_moves_bias_toward_balance():
    """A rigged router that always prefers expert 0: the bias of 0 falls, of 1 rises, and routing by
    z + b ends up using both; with balancing off the bias stays 0."""
    gen = torch.Generator().manual_seed(0)
    z = torch.tensor([[2.0, 0.0]]).repeat(64, 1) + 0.3 * torch.randn(64, 2, generator=gen)
    for enabled, expect_balanced in ((True, True), (False, False)):
        bias = torch.zeros(2)
        bal = Balancer(bias, BalanceConfig(enabled=enabled, eta=0.05, target="uniform"))
        first_usage = None
        for _ in range(300):
            alpha = gumbel_weights(z, bias, 1.0, gen)
            bal.update(alpha)
            first_usage = first_usage if first_usage is not None else bal.usage_K.clone()
        share_0 = ((z + bias).argmax(dim=1) == 0).float().mean().item()
        if expect_balanced:
            assert bias[0] < 0 < bias[1]
            assert 0.2 < share_0 < 0.8
        else:
            assert torch.all(bias == 0) and share_0 > 0.95


def test_balance_toward_target_shares_keeps_an_unequal_split():
    """A router whose images belong 70 / 30 to two experts: balancing toward 1/K drives the soft usage to 50 / 50
    and moves images to expert 1; balancing toward the targets' shares holds the usage at 70 / 30 and routes
    more of them to expert 0. ``Balancer.toward`` takes the share from the targets; a share that is not a
    distribution, a "targets" balancer without one, or an unknown target, is refused."""
    z = torch.cat([torch.tensor([[1.5, 0.0]]).repeat(70, 1), torch.tensor([[0.0, 1.5]]).repeat(30, 1)])
    z = z + 0.5 * torch.randn(100, 2, generator=torch.Generator().manual_seed(0))
    share = torch.tensor([0.7, 0.3])
    usage, routed_0 = {}, {}
    target_S = torch.cat([torch.zeros(70, dtype=torch.long), torch.ones(30, dtype=torch.long)])
    for target in ("uniform", "targets"):
        gen = torch.Generator().manual_seed(1)
        bias = torch.zeros(2)
        bal = Balancer.toward(bias, BalanceConfig(eta=0.05, target=target), target_S)
        assert (bal.share_K is None) == (target == "uniform")
        for _ in range(400):
            bal.update(gumbel_weights(z, bias, 1.0, gen))
        usage[target] = bal.usage_K.clone()
        routed_0[target] = ((z + bias).argmax(dim=1) == 0).float().mean().item()
    assert torch.allclose(usage["uniform"], torch.tensor([0.5, 0.5]), atol=0.04)
    assert torch.allclose(usage["targets"], share, atol=0.04)
    assert routed_0["targets"] >= 0.7 > routed_0["uniform"] + 0.05
    assert torch.allclose(bal.share_K, share)
    with pytest.raises(ValueError, match="sum to 1"):
        Balancer(torch.zeros(2), BalanceConfig(), torch.tensor([0.7, 0.7]))
    with pytest.raises(ValueError, match="needs share_K"):
        Balancer(torch.zeros(2), BalanceConfig(target="targets"))
    with pytest.raises(ValueError, match="takes no share_K"):
        Balancer(torch.zeros(2), BalanceConfig(target="uniform"), share)
    with pytest.raises(ValueError, match="balance target"):
        BalanceConfig(target="equal")


def test_balance_config_of_a_maps_gate():
    """A gate retrained on a map's experts balances as the map's did: off stays off, the target and tau
    carry over, and a map from before the target was recorded gets ALF-LB's uniform rule."""
    cfg = BalanceConfig.of_gate({"balance": False, "tau": 0.5, "balance_target": "targets"})
    assert (cfg.enabled, cfg.tau, cfg.target) == (False, 0.5, "targets")
    assert BalanceConfig.of_gate({"balance": True, "tau": 1.0}) == BalanceConfig(target="uniform")


def test_hard_mixture_runs_one_expert_and_trains_the_gate():
    from mace_engine.train.joint import mixture_weights

    logits = torch.tensor([[0.2, 1.5, -0.3], [2.0, 0.1, 0.0]], requires_grad=True)
    alpha = torch.softmax(logits, dim=1)
    mix = mixture_weights(alpha, hard=True)
    assert torch.equal(mix.detach(), torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]]))
    preds = torch.randn(3, 2, 3, requires_grad=True)  # (K, B, 3): expert k's point for image b
    y = torch.einsum("bk,kbc->bc", mix, preds)
    assert torch.allclose(y, torch.stack([preds[1, 0], preds[0, 1]]))  # exactly the selected expert
    y.square().sum().backward()
    assert preds.grad[2].abs().sum() == 0 and preds.grad[0, 0].abs().sum() == 0  # unselected experts: no gradient
    assert logits.grad.abs().sum() > 0  # the gate still learns through the soft weights
    assert torch.equal(mixture_weights(alpha, hard=False), alpha)


def test_gate_state_dict_describes_itself():
    g = Gate(GateConfig(channels=64, experts=3, hidden=32))
    g.bias_K += torch.tensor([0.1, -0.2, 0.1])
    h = gate_from_state_dict(g.state_dict())
    x = embed(torch.randn(64, 5, 7))[None]
    torch.testing.assert_close(g(x), h(x))
    assert torch.equal(h.bias_K, g.bias_K) and h.cfg.experts == 3 and h.cfg.hidden == 32


def test_gate_on_visual_words_saves_its_codebook_and_old_gates_still_load():
    """A VLAD gate's words travel in its state dict (the map describes its gate); a mean/std gate's state
    dict (maps before the words) has none and still builds a mean/std gate."""
    from mace_engine.model.visual_words import visual_words

    gen = torch.Generator().manual_seed(0)
    words = visual_words(torch.randn(2000, 16, generator=gen), 8)
    g = Gate(GateConfig(channels=16, experts=3, hidden=32, words=8), words)
    h = gate_from_state_dict(g.state_dict())
    feats = torch.randn(16, 6, 9, generator=gen)
    assert h.cfg.words == 8 and torch.equal(h.words_WC, g.words_WC)
    assert h.embed(feats).shape == (8 * 16,)
    torch.testing.assert_close(g(g.embed(feats)[None]), h(h.embed(feats)[None]))
    old = gate_from_state_dict(Gate(GateConfig(channels=16, experts=3, hidden=32)).state_dict())
    assert old.cfg.words == 0 and old.words_WC is None and old.embed(feats).shape == (32,)
    with pytest.raises(ValueError, match="codebook"):
        Gate(GateConfig(channels=16, experts=3, words=8), words[:4])


def test_gate_memory_votes_for_the_nearest_samples_and_travels_in_the_state_dict():
    """A gate with a retrieval memory routes an image to the target of its nearest training samples even
    where its (untrained) MLP would not; where the MLP is sure of an expert the vote does not name, the MLP
    still decides (the vote's floor). The memory (PCA, fp16) and its k are in the state dict."""
    gen = torch.Generator().manual_seed(0)
    centres_KD = 3 * torch.randn(3, 32, generator=gen)
    target_S = torch.arange(3).repeat_interleave(40)
    emb_SD = centres_KD[target_S] + 0.5 * torch.randn(120, 32, generator=gen)
    query_QD, truth_Q = centres_KD.repeat(5, 1) + 0.5 * torch.randn(15, 32, generator=gen), torch.arange(3).repeat(5)
    g = Gate(GateConfig(channels=16, experts=3, hidden=32))
    mlp_only = g.route(query_QD)[0]
    g.remember(emb_SD, target_S, knn=5, dims=8)
    assert (g.cfg.memory, g.cfg.memory_dims, g.cfg.knn) == (120, 8, 5) and g.memory_MR.dtype == torch.float16
    assert torch.equal(g.route(query_QD)[0], truth_Q) and not torch.equal(mlp_only, truth_Q)
    torch.testing.assert_close(g.vote(emb_SD[:1]), torch.tensor([[1.0, 0.0, 0.0]]))
    assert torch.allclose(g.probs(query_QD).sum(dim=1), torch.ones(15))
    h = gate_from_state_dict(g.state_dict())
    assert (h.cfg.memory, h.cfg.memory_dims, h.cfg.knn) == (120, 8, 5)
    torch.testing.assert_close(h.probs(query_QD), g.probs(query_QD))
    g.bias_K += torch.tensor([0.0, 0.0, 20.0])  # the MLP (biased) is all but certain of expert 2
    assert g.route(query_QD[:1])[0].item() == 2  # ... at power 1: log(0.01 / 1.01) = -4.6 against 20
    g.set_vote_power(8.0)  # the vote weighed 8x: 8 x -4.6 = -37 against the bias's 20
    assert g.route(query_QD[:1])[0].item() == truth_Q[0].item()
    # the confidence reported stays the product's (power 1), not the sharpened routing probability (~1)
    k_Q, conf_Q = g.route(query_QD)
    torch.testing.assert_close(conf_Q, g.probs(query_QD, power=1.0)[torch.arange(15), k_Q])
    assert g.probs(query_QD)[0, k_Q[0]] > 0.99 > conf_Q[0]
    # one readout (what a query asks of the gate) runs the MLP once and gives probs, confidence and vote alike
    calls = []
    hook = g.fc3.register_forward_hook(lambda *_: calls.append(1))
    r = g.readout(query_QD)
    hook.remove()
    assert len(calls) == 1 and torch.equal(r.probs_BK, g.probs(query_QD)) and torch.equal(r.vote_BK, g.vote(query_QD))
    torch.testing.assert_close(r.confidence(k_Q), conf_Q)
    h = gate_from_state_dict(g.state_dict())
    assert h.cfg.vote_power == 8.0 and torch.equal(h.route(query_QD)[0], g.route(query_QD)[0])
    g.set_vote_power(0.0)  # the MLP alone
    torch.testing.assert_close(g.probs(query_QD), torch.softmax(g(query_QD) + g.bias_K, dim=-1))
    torch.testing.assert_close(g.route(query_QD)[1], g.probs(query_QD).max(dim=1).values)  # power <= 1: as routed
    old_sd = {k: v for k, v in g.state_dict().items() if k != "vote_power"}  # session 33's memories: power 1
    assert gate_from_state_dict(old_sd).cfg.vote_power == 1.0
    with pytest.raises(ValueError, match="knn >= 1"):
        Gate(GateConfig(channels=16, experts=3)).remember(emb_SD, target_S, knn=0, dims=8)
    with pytest.raises(ValueError, match="finite power"):
        g.set_vote_power(float("inf"))
    with pytest.raises(ValueError, match="gate memory"):
        Gate(GateConfig(channels=16, experts=3)).set_vote_power(2.0)


def test_vlad_matches_its_definition_and_the_codebook_is_deterministic():
    """VLAD against a loop over the words (unit residuals to the nearest word, summed, each word's sum and
    then the whole normalised); spherical k-means gives unit words, the same for a seed, and words that
    separate well-separated clusters."""
    from mace_engine.model.visual_words import visual_words, vlad

    gen = torch.Generator().manual_seed(1)
    centres = 10 * torch.eye(16)[:4]  # four orthogonal directions: k-means++ seeds one word in each
    feats = centres[torch.arange(400) % 4] + 0.5 * torch.randn(400, 16, generator=gen)
    unit = torch.nn.functional.normalize(feats, dim=1)
    for seed in range(5):
        words = visual_words(feats, 4, seed=seed)
        assert torch.equal(words, visual_words(feats, 4, seed=seed))
        torch.testing.assert_close(words.norm(dim=1), torch.ones(4))
        nearest = (unit @ words.T).argmax(1)
        for w in range(4):  # converged: each word is the normalised mean of the features nearest it
            torch.testing.assert_close(words[w], torch.nn.functional.normalize(unit[nearest == w].mean(0), dim=0))
        assigned = [nearest[torch.arange(400) % 4 == c].unique().tolist() for c in range(4)]
        assert all(len(a) == 1 for a in assigned) and len({a[0] for a in assigned}) == 4  # one word per cluster
    words = torch.nn.functional.normalize(torch.randn(3, 16, generator=gen), dim=1)  # VLAD of any codebook
    nearest = (unit @ words.T).argmax(1)
    ref = []
    for w in range(3):
        r = (unit[nearest == w] - words[w]).sum(0)
        ref.append(r / r.norm() if r.norm() > 0 else r)
    ref = torch.cat(ref)
    torch.testing.assert_close(vlad(feats, words), ref / ref.norm())
    with pytest.raises(ValueError, match="at least"):
        visual_words(feats[:3], 4)


def test_view_embeddings_are_the_gate_inputs_of_each_augmented_view():
    """The gate also trains on the buffer's augmented views: each view's input is ``embed`` over exactly its
    own cells, views with too few cells are left out, and the rows of all views cover the buffer once."""
    from mace_engine.model.gate import MIN_EMBED_CELLS
    from mace_engine.train.buffer import TrainingBuffer
    from mace_engine.train.gate_training import rows_per_view, view_embeddings

    gen = torch.Generator().manual_seed(0)
    view_N = torch.tensor([2] * 12 + [0] * 9 + [1] * 3 + [2] * 4)  # view 1 has too few cells; rows interleaved
    feats = (torch.randn(len(view_N), 16, generator=gen) + view_N[:, None]).half()
    buf = TrainingBuffer(feats, torch.zeros(len(view_N), 2), view_N, torch.zeros(3, 3, 4), torch.zeros(3, 3, 3),
                         torch.tensor([0, 0, 1]))
    rows_V = rows_per_view(buf)
    assert sorted(torch.cat(rows_V).tolist()) == list(range(len(view_N)))
    assert all(bool((view_N[r] == v).all()) for v, r in enumerate(rows_V))
    emb, idx = view_embeddings(buf, rows_V)
    assert idx.tolist() == [0, 2] and 3 < MIN_EMBED_CELLS and emb.shape == (2, 32)
    torch.testing.assert_close(emb[1], embed(feats[view_N == 2].float().T))
    words = torch.nn.functional.normalize(torch.randn(4, 16, generator=gen), dim=1)
    emb_w, _ = view_embeddings(buf, rows_V, words)
    assert emb_w.shape == (2, 64)
    torch.testing.assert_close(emb_w[0], embed(feats[view_N == 0].float().T, None, words))


def test_training_images_are_routed_without_their_own_memory_samples():
    """A gate with a memory finds each mapping image (and its augmented views) in it; the mapping's routing
    stats and figure skip an image's own samples, so they say how a photo taken there would be routed.
    Here an image whose neighbours all name expert 0 carries target 2 (itself and its view): with its own
    samples voting it goes to 2, without them to 0. ``_GateData.own_samples`` maps samples to images."""
    from mace_engine.train.buffer import TrainingBuffer
    from mace_engine.train.gate_training import GateTrainConfig
    from mace_engine.train.mapping import _GateData

    gen = torch.Generator().manual_seed(0)
    centres_KD = 3 * torch.randn(3, 32, generator=gen)
    target_S = torch.cat([torch.tensor([2, 2]), torch.arange(3).repeat_interleave(20)])
    emb_SD = centres_KD[torch.cat([torch.tensor([0, 0]), target_S[2:]])] + 0.3 * torch.randn(62, 32, generator=gen)
    emb_SD[1] = emb_SD[0] + 0.05 * torch.randn(32, generator=gen)  # a view: nearer its image than anything else
    g = Gate(GateConfig(channels=16, experts=3, hidden=32))
    g.remember(emb_SD, target_S, knn=2, dims=8, power=16.0)
    skip_BM = torch.zeros(1, 62, dtype=torch.bool)
    skip_BM[0, :2] = True  # sample 0 is the image, sample 1 its view
    assert g.route(emb_SD[:1])[0].item() == 2 and g.route(emb_SD[:1], skip_BM)[0].item() == 0
    torch.testing.assert_close(g.vote(emb_SD[:1], skip_BM), torch.tensor([[1.0, 0.0, 0.0]]))

    view_N = torch.tensor([0] * 9 + [1] * 3 + [2] * 9)  # views of frames 0, 0, 1; view 1 too few cells
    buf = TrainingBuffer(torch.randn(len(view_N), 16, generator=gen).half(), torch.zeros(len(view_N), 2), view_N,
                         torch.zeros(3, 3, 4), torch.zeros(3, 3, 3), torch.tensor([0, 0, 1]))
    data = _GateData([], buf, torch.zeros(2, 32), [torch.arange(9), torch.arange(12, 21)], GateTrainConfig(), None, None)
    assert data.frame_S.tolist() == [0, 1, 0, 1]  # the two images, then views 0 (frame 0) and 2 (frame 1)
    assert data.own_samples().tolist() == [[True, False, True, False], [False, True, False, True]]


def test_expert_losses_in_chunks_equal_each_images_own_loss():
    """The gate's targets run all images' cells through each expert in chunks; every image's row must still
    be the mean reprojection loss over its own (sampled) cells, ``inf`` for an image without cells."""
    from mace_engine.model.head import ExpertHead, HeadConfig
    from mace_engine.train.buffer import TrainingBuffer
    from mace_engine.train.gate_targets import TARGET_LOSS, expert_losses
    from mace_engine.train.loss import reprojection_loss

    gen = torch.Generator().manual_seed(0)
    N, V = 40, 3
    view_N = torch.randint(V, (N,), generator=gen)
    w2c_V34 = torch.eye(4)[:3].repeat(V, 1, 1)
    w2c_V34[:, :, 3] = torch.randn(V, 3, generator=gen)
    K_V33 = torch.tensor([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]]).repeat(V, 1, 1)
    buf = TrainingBuffer(torch.randn(N, 16, generator=gen).half(), torch.rand(N, 2, generator=gen) * 80, view_N,
                         w2c_V34, K_V33, torch.arange(V))
    heads = [ExpertHead(HeadConfig(16, 32, 1, 2), torch.randn(2, 3, generator=gen) * 3 + torch.tensor([0, 0, 5.0]))
             for _ in range(2)]
    rows_F = [torch.arange(0, 13), torch.arange(13, 13), torch.arange(13, 40)]
    out = expert_losses(heads, buf, rows_F, 10.0, cells=20, seed=1, bf16=False, chunk=7)
    pick = torch.Generator().manual_seed(1)
    for i, rows in enumerate(rows_F):
        r = rows[torch.randperm(len(rows), generator=pick)[:20]]  # the same sampling, image by image
        for k, e in enumerate(heads):
            if len(r) == 0:
                assert out[i, k] == float("inf")
                continue
            with torch.no_grad():
                ref, _ = reprojection_loss(e.points(buf.feats_NC[r].float()), buf.pixel_N2[r],
                                           w2c_V34[view_N[r]], K_V33[view_N[r]], 10.0, TARGET_LOSS)
            assert out[i, k].item() == pytest.approx(ref.item(), rel=1e-5)


def test_staged_targets_are_the_reference_on_the_cells_they_read(caplog):
    """``expert_targets`` reads every expert on each sample's first cells, then more cells only for the
    experts still close to the best: z = 0 leaves no call open (the argmin over the first cells), an
    infinite z opens all (the reference's argmin over every sampled cell), and z = 3 gets the clear calls
    right at under half the reference's reads. The buffer's pixels are two experts' projections (2 px of
    noise), half the samples each (their centres a metre apart); a third expert, the first nudged, makes close
    calls; a fourth, the first shifted by a metre, never wins."""
    from mace_engine.model.head import ExpertHead, HeadConfig
    from mace_engine.train.buffer import TrainingBuffer
    from mace_engine.train.gate_targets import expert_losses, expert_targets

    gen = torch.Generator().manual_seed(0)
    N, V, S = 3000, 30, 30
    view_N = torch.randint(V, (N,), generator=gen)
    w2c_V34 = torch.eye(4)[:3].repeat(V, 1, 1)
    w2c_V34[:, :, 3] = 0.3 * torch.randn(V, 3, generator=gen)
    K_V33 = torch.tensor([[100.0, 0, 40], [0, 100.0, 30], [0, 0, 1]]).repeat(V, 1, 1)
    feats_NC = torch.randn(N, 16, generator=gen).half()
    centres = torch.tensor([[0.0, 0, 5], [1.0, 0, 6]])
    torch.manual_seed(0)  # the heads' initialisation
    heads = [ExpertHead(HeadConfig(16, 32, 1, 2), centres + torch.tensor([0.0, float(k == 1), 0])) for k in range(4)]
    with torch.no_grad():
        for p, q in zip(heads[2].parameters(), heads[0].parameters()):
            p.copy_(q + 0.002 * torch.randn(p.shape, generator=gen))
        heads[3].load_state_dict(heads[0].state_dict())
        heads[3].centres += torch.tensor([1.0, 0, 0])
        rows_S = list(torch.split(torch.randperm(N, generator=gen), N // S))
        pixel_N2 = torch.zeros(N, 2)
        for s, rows in enumerate(rows_S):  # even samples seen by expert 0, odd by expert 1
            cam = torch.einsum("nij,nj->ni", w2c_V34[view_N[rows], :, :3], heads[s % 2].points(feats_NC[rows].float()))
            cam += w2c_V34[view_N[rows], :, 3]
            uv = torch.einsum("nij,nj->ni", K_V33[view_N[rows]], cam)
            pixel_N2[rows] = uv[:, :2] / uv[:, 2:] + 2 * torch.randn(len(rows), 2, generator=gen)
    buf = TrainingBuffer(feats_NC, pixel_N2, view_N, w2c_V34, K_V33, torch.arange(V))
    rows_S.append(torch.arange(0))  # a sample without cells: expert 0, as the reference's all-inf row
    full = expert_losses(heads, buf, rows_S, 10.0, cells=64, seed=3, bf16=False).argmin(1)
    firsts = expert_losses(heads, buf, rows_S, 10.0, cells=4, seed=3, bf16=False).argmin(1)
    odd = torch.arange(S) % 2 == 1
    assert (full[:S][odd] == 1).all() and (full[:S][~odd] != 1).all() and not (full == 3).any() and full[-1] == 0
    assert (full != firsts).any()  # four cells do not tell the twins apart everywhere, or the test proves nothing
    staged = lambda z: expert_targets(heads, buf, rows_S, 10.0, 64, 3, False, first=4, z=z)
    assert torch.equal(staged(0.0), firsts) and torch.equal(staged(float("inf")), full)
    assert torch.equal(expert_targets(heads, buf, rows_S, 10.0, 64, 3, False, first=64), full)
    with caplog.at_level(logging.INFO, logger="mace_engine.train.gate_targets"):
        mid = staged(3.0)
    # the clear calls as the reference; the twins' samples to a twin, mostly the reference's (their means
    # are within noise of each other: a round may drop the one the last cells would have favoured)
    assert torch.equal(mid[:S][odd], full[:S][odd]) and (mid[:S][~odd] != 1).all() and not (mid == 3).any()
    assert (mid == full).float().mean() >= 0.9
    read, total = map(int, re.search(r"(\d+) of the reference's (\d+) expert-cell", caplog.text).groups())
    assert read < total / 2  # the far expert and the clear calls stop early


def test_mace_map_routes_saves_and_loads(k2_map):
    from mace_engine.model.mapfile import load_map

    from mace_engine.precision import bf16_is_native

    m = load_map(k2_map)
    assert len(m.experts) == 2 and m.gate is not None
    assert m.config["map"]["train"]["bf16"] is bf16_is_native()  # auto precision, resolved and recorded
    assert m.config["map"]["gate"]["augmented_views"] is True
    assert len(m.gate["targets"]) == len(m.scene["mapping_cameras"])  # the images' targets, not the views'
    r = m.stats["routing"]
    assert r["own_samples_skipped"] is False  # no memory: nothing of its own to skip
    # the gate routes training frames to the expert that explains them best (or their own region)
    assert max(r["target_accuracy"], r["cluster_accuracy"]) > 0.9, r
    assert sum(m.stats["cluster_sizes"]) == len(m.scene["mapping_cameras"]) and min(m.stats["cluster_sizes"]) > 0
    hist = m.gate["history"]
    assert hist["gate"] and hist["joint"] and "usage" in hist["joint"][-1] and "bias" in hist["joint"][-1]
    # the gate kept is trained afresh after the joint phase: its ALF-LB state starts at zero bias
    assert hist["final_gate"][0]["it"] == 0 and max(abs(b) for b in hist["final_gate"][0]["bias"]) < 0.01
    assert BalanceConfig.of_gate(m.gate) == BalanceConfig()  # the map records how its gate was balanced
    # the shared start: half of the experts' 0.8 x 400 steps on one head over every frame, then 80 per expert
    assert m.config["map"]["shared_start"] == 0.5
    assert [h[-1]["it"] + 1 for h in m.stats["shared_history"]] == [160]
    assert [h[-1]["it"] + 1 for h in m.stats["expert_history"]] == [80, 80]
    info = json.loads(mace("info", k2_map, "--json").stdout)
    assert info["experts"] == 2 and info["gate"] is True and info["gate_words"] == GateTrainConfig().words > 0
    assert m.gate["state_dict"]["words_WC"].shape == (GateTrainConfig().words, 64)  # the map holds its codebook
    # each expert has its own region's decoder centres: info names every expert's count, not the first's
    per_expert = [e.cfg.n_centres for e in m.experts]
    assert info["decoder_centres_per_expert"] == per_expert and info["decoder_centres"] == max(per_expert)
    text = mace("info", k2_map).stdout
    assert f"VLAD on {GateTrainConfig().words} visual words" in text
    assert "iterations in " in text and ", experts from a shared start (50 %)" in text, text
    assert (f"{per_expert[0]} decoder centre(s)" if len(set(per_expert)) == 1
            else " / ".join(map(str, per_expert)) + " decoder centres") in text, text


def test_mapping_with_gate_knn_keeps_a_memory_and_routes_training_images_without_it(tiny_scene, tmp_path):
    """``mace map --gate-knn N --gate-vote-power P`` end to end (short budgets: this checks the path, not
    accuracy): the map's gate remembers the mapping images and their augmented views, records N and P, and
    its training-image routing stats are taken with each image's own samples skipped."""
    from mace_engine.model.gate import memory_summary
    from mace_engine.model.mapfile import load_map

    out = tmp_path / "knn.mace"
    mace("map", tiny_scene, "-o", out, "--experts", "2", "--iterations", "200", "--buffer", "60000", "--batch", "1280",
         "--width", "128", "--gate-knn", "3", "--gate-vote-power", "4", "--gate-iterations", "300")
    m = load_map(out)
    assert m.map_config["gate"]["iterations"] == 300
    frames = len(m.scene["mapping_cameras"])
    mem = memory_summary(m.gate["state_dict"])
    assert mem is not None and mem["samples"] > frames and (mem["knn"], mem["vote_power"]) == (3, 4.0)
    r = m.stats["routing"]
    assert r["own_samples_skipped"] is True and 0 <= r["target_accuracy"] <= 1 and sum(r["usage"]) == frames
    assert np.bincount([c["expert"] for c in m.scene["mapping_cameras"]], minlength=2).tolist() == r["usage"]


def test_a_map_whose_codebook_does_not_fit_its_gate_is_a_clear_error(k2_map, tmp_path):
    from mace_engine.errors import MaceError
    from mace_engine.model.mapfile import content_digest, load_map

    d = torch.load(k2_map, weights_only=True)
    d["gate"]["state_dict"]["words_WC"] = d["gate"]["state_dict"]["words_WC"][:4]  # fc1 still takes 32 words
    d["digest"] = content_digest(d)  # a map written so, not one damaged on the way (that is the digest's error)
    torch.save(d, tmp_path / "bad.mace")
    with pytest.raises(MaceError, match="bad.mace: gate weights do not describe a gate"):
        load_map(tmp_path / "bad.mace")


def test_gate_options_reach_the_config_and_reject_negatives(tiny_scene, tmp_path):
    import argparse

    from mace_engine.cli.common import add_mapping_options, mapping_config
    from mace_engine.errors import MaceError

    p = argparse.ArgumentParser()
    add_mapping_options(p)
    assert mapping_config(p.parse_args(["--gate-words", "0"])).gate.words == 0
    assert mapping_config(p.parse_args([])).gate.words == GateTrainConfig().words
    assert mapping_config(p.parse_args(["--gate-knn", "5"])).gate.knn == 5
    assert mapping_config(p.parse_args([])).gate.knn == GateTrainConfig().knn
    with pytest.raises(MaceError, match="--gate-knn must be >= 0"):
        mapping_config(p.parse_args(["--gate-knn", "-1"]))
    assert mapping_config(p.parse_args(["--gate-iterations", "600"])).gate.iterations == 600
    assert mapping_config(p.parse_args([])).gate.iterations == GateTrainConfig().iterations
    with pytest.raises(MaceError, match="--gate-iterations must be >= 1"):
        mapping_config(p.parse_args(["--gate-iterations", "0"]))
    with pytest.raises(MaceError, match="--iterations must be >= 1, got 0"):
        mapping_config(p.parse_args(["--iterations", "0"]))
    assert mapping_config(p.parse_args(["--gate-vote-power", "4"])).gate.vote_power == 4.0
    assert mapping_config(p.parse_args([])).gate.vote_power == GateTrainConfig().vote_power == 16.0
    for bad in ("-1", "inf", "nan"):
        with pytest.raises(MaceError, match="--gate-vote-power must be finite and >= 0"):
            mapping_config(p.parse_args(["--gate-vote-power", bad]))
    r = subprocess.run([sys.executable, "-m", "mace_engine", "map", str(tiny_scene), "-o", str(tmp_path / "m.mace"),
                        "--experts", "2", "--gate-words", "-1"], capture_output=True, text=True, timeout=300)
    assert r.returncode != 0 and "--gate-words must be >= 0" in r.stderr and not (tmp_path / "m.mace").exists()


def test_poker_and_mace_report_the_same_format(k2_map, tiny_scene, tmp_path):
    rows = {}
    for routing in ("gate", "all"):
        out = tmp_path / f"{routing}.json"
        mace("eval", k2_map, tiny_scene, "--split", "test", "--routing", routing, "--json", out)
        rows[routing] = json.loads(out.read_text())
    g, p = rows["gate"], rows["all"]
    assert g["summary"].keys() == p["summary"].keys() and g["frames"][0].keys() == p["frames"][0].keys()
    assert {f["expert"] for f in g["frames"]} <= {0, 1} and all(0.5 <= f["gate_confidence"] <= 1 for f in g["frames"])
    # Poker tries both experts: it never ends with fewer inliers than the gate's choice
    assert all(fp["inliers"] >= fg["inliers"] for fg, fp in zip(g["frames"], p["frames"]))
    assert all(f["experts_run"] == 1 and f["routed_expert"] == f["expert"] for f in g["frames"])
    assert all(f["experts_run"] == 2 for f in p["frames"])
    assert all(f["gate_vote"] is None for f in g["frames"] + p["frames"])  # no memory, no vote


def test_a_map_whose_gate_has_a_memory_saves_loads_and_localizes(k2_map, tiny_scene, tmp_path):
    """The k2 map's gate given a memory of its mapping images (as ``build_map`` does with ``--gate-knn``):
    the map file carries it, ``mace info`` reports it, and ``mace eval`` routes with it, one expert a query."""
    from mace_engine.data import load_capture
    from mace_engine.encoders import encoder_from_info
    from mace_engine.model.mapfile import load_map, save_map
    from mace_engine.train.gate_training import image_embeddings

    m = load_map(k2_map)
    gate = gate_from_state_dict(m.gate["state_dict"])
    frames = load_capture(tiny_scene).split("train")
    min_std = m.config["map"]["buffer"]["min_cell_std"]
    emb_FD = image_embeddings(encoder_from_info(m.encoder, None), frames, m.short_side, min_std, gate.words_WC)
    gate.remember(emb_FD, torch.tensor(m.gate["targets"]), knn=3, dims=16, power=2.0)
    m.gate = {**m.gate, "state_dict": gate.state_dict()}
    save_map(m, tmp_path / "memory.mace")
    info = json.loads(mace("info", tmp_path / "memory.mace", "--json").stdout)
    assert info["gate_memory"] == {"samples": len(frames), "dims": 16, "knn": 3, "vote_power": 2.0}
    assert "3 nearest vote (power 2)" in mace("info", tmp_path / "memory.mace").stdout
    assert json.loads(mace("info", k2_map, "--json").stdout)["gate_memory"] is None
    mace("eval", tmp_path / "memory.mace", tiny_scene, "--json", tmp_path / "eval.json")
    frames_out = json.loads((tmp_path / "eval.json").read_text())["frames"]
    assert frames_out and all(f["experts_run"] == 1 and 0 < f["gate_confidence"] <= 1 for f in frames_out)
    # the routed expert's share of the 3 nearest mapping images' vote: 0, 1/3-ish, 2/3-ish or 1
    assert all(0 <= f["gate_vote"] <= 1 for f in frames_out) and max(f["gate_vote"] for f in frames_out) > 0.5
    # the bench puts the same map without its memory beside it: same experts, the MLP's routing alone
    (tmp_path / "maps").mkdir()
    (tmp_path / "memory.mace").rename(tmp_path / "maps" / "MACE.mace")
    mace("bench", "localization", tiny_scene, "--variants", "MACE", "--from-maps", tmp_path / "maps",
         "--json", tmp_path / "bench.json")
    data = json.loads((tmp_path / "bench.json").read_text())
    rows = {r["method"]: r for r in data["rows"]}
    assert (data["gate_knn"], data["gate_vote_power"]) == (3, 2.0)
    bare, full = rows["MACE w/o gate memory"], rows["MACE"]
    assert bare["experts_run_mean"] == 1 and bare["routing_accuracy"] is not None
    assert bare["map_mb"] == full["map_mb"] and 0 < bare["active_mb"] < full["active_mb"]


def test_fallback_tries_the_runner_up_only_where_the_routed_expert_fails(k2_map, tiny_scene, tmp_path):
    """``--fallback 1``: a localized query costs one expert and keeps the gate's pose; a rejected one (here:
    every query, the guard asks for more inliers than there are cells) also runs the other expert, keeps
    the most inliers like Poker, and still reports the gate's own choice."""
    def run(*extra):
        out = tmp_path / "r.json"
        mace("eval", k2_map, tiny_scene, "--split", "test", "--json", out, *extra)
        return json.loads(out.read_text())["frames"]
    gate, fb = run(), run("--fallback", "1")
    for g, f in zip(gate, fb):
        assert f["routed_expert"] == g["expert"]
        if g["localized"]:
            assert (f["experts_run"], f["expert"], f["c2w"]) == (1, g["expert"], g["c2w"])
        else:
            assert f["experts_run"] == 2 and f["inliers"] >= g["inliers"]
    impossible = ("--min-inliers", "100000", "--no-refine")  # (the refinement could localize a rejected pose)
    poker, fb = run("--routing", "all", *impossible), run("--fallback", "1", *impossible)
    assert not any(f["localized"] for f in fb) and all(f["experts_run"] == 2 for f in fb)
    assert [f["inliers"] for f in fb] == [f["inliers"] for f in poker]
    assert [f["expert"] for f in fb] == [f["expert"] for f in poker]


def test_interleaved_evaluation_gives_each_localizer_its_own_poses(k2_map, tiny_scene):
    """``evaluate_many`` (the bench: every row localizes each query in turn, so latencies share the machine's
    state) returns per localizer exactly what ``evaluate`` returns for it alone."""
    from mace_engine.data import load_capture
    from mace_engine.encoders import encoder_from_info
    from mace_engine.localize.evaluate import evaluate, evaluate_many
    from mace_engine.localize.localizer import Localizer
    from mace_engine.model.mapfile import load_map

    m = load_map(k2_map)
    enc = encoder_from_info(m.encoder, None)
    capture = load_capture(tiny_scene)
    locs = {"gate": Localizer(m, enc), "all": Localizer(m, enc, routing="all"),
            "fallback": Localizer(m, enc, fallback=1)}
    together = evaluate_many(locs, capture, "test")
    assert list(together) == list(locs)
    for name, loc in locs.items():
        alone = evaluate(loc, capture, "test")
        keys = ("name", "localized", "c2w", "inliers", "expert", "routed_expert", "experts_run", "t_err_unguarded_cm")
        assert [[f[k] for k in keys] for f in together[name]["frames"]] == [[f[k] for k in keys] for f in alone["frames"]]
        assert together[name]["summary"]["pct_localized"] == alone["summary"]["pct_localized"]


def test_a_photo_splats_from_the_expert_that_localized_it(k2_map, tiny_scene):
    """``make_view(expert=k)`` (photo splats after a fallback): the depths are expert k's, not the routed one's;
    without it, or naming the routed expert, the view is the routed expert's."""
    from mace_engine.data import load_capture
    from mace_engine.data.images import load_frame_image
    from mace_engine.encoders import encoder_from_info
    from mace_engine.localize.localizer import Localizer
    from mace_engine.model.mapfile import load_map
    from mace_engine.splat.views import make_view

    m = load_map(k2_map)
    loc = Localizer(m, encoder_from_info(m.encoder, None))
    frame = load_capture(tiny_scene).split("test")[0]
    feats, _, routed, _ = loc.predict(load_frame_image(frame, m.short_side)[0])
    other = 1 - routed
    c2w = torch.as_tensor(frame.c2w_44, dtype=torch.float32)
    h, w = feats.shape[1:]

    def logdepth(expert):  # the camera-frame log z of that expert's points, as make_view computes it
        z = ((loc.expert_points(feats, expert) - c2w[:3, 3]) @ c2w[:3, :3])[:, 2].clamp(0.05, 1000.0)
        return torch.log(z).reshape(1, h, w)

    by_default, by_routed, by_other = (make_view(loc, frame, expert=e) for e in (None, routed, other))
    assert by_default.expert == by_routed.expert == routed and by_other.expert == other
    assert torch.allclose(by_default.logdepth_1hw, logdepth(routed), atol=1e-5)
    assert torch.equal(by_routed.logdepth_1hw, by_default.logdepth_1hw)
    assert torch.allclose(by_other.logdepth_1hw, logdepth(other), atol=1e-5)
    assert (by_other.logdepth_1hw - by_default.logdepth_1hw).abs().max() > 1e-2  # two experts, two depths
    # the features localizing computed (``mace localize --splat-head``): the same view, the encoder run once
    res = loc.localize(*load_frame_image(frame, m.short_side))
    assert res.feats_Chw is not None and torch.equal(res.feats_Chw, feats) and "feats_Chw" not in res.to_dict()
    for e, view in ((routed, by_routed), (other, by_other)):
        given = make_view(loc, frame, expert=e, feats_Chw=res.feats_Chw)
        assert given.expert == e and torch.equal(given.logdepth_1hw, view.logdepth_1hw)
        assert torch.equal(given.feats_Chw, view.feats_Chw) and torch.equal(given.image_3HW, view.image_3HW)
    with pytest.raises(ValueError, match="without expert"):
        make_view(loc, frame, feats_Chw=res.feats_Chw)


def test_localization_bench_rejects_unknown_variants(tmp_path):
    """A typo in ``--variants`` is a one-line error naming the choices, before any mapping starts."""
    from mace_engine.bench.localization import run_localization_bench
    from mace_engine.errors import MaceError
    from mace_engine.train.mapping import MapConfig

    with pytest.raises(MaceError, match="MACE w/o ALF-LB"):
        run_localization_bench(tmp_path, MapConfig(), 2, variants=("ACE", "MACE w/o balance"))


def test_localization_bench_end_to_end(tiny_scene, tmp_path):
    """``mace bench localization`` on a tiny budget: one run maps ACE and MACE, evaluates Poker on MACE's
    experts, and writes the issue's JSON rows, the Markdown table and the routing figure."""
    out = tmp_path / "bench.json"
    md, png = tmp_path / "bench.md", tmp_path / "routing.png"
    kept = tmp_path / "maps"
    mace("bench", "localization", tiny_scene, "--experts", "2", "--variants", "ACE,MACE", "--iterations", "60",
         "--batch", "1024", "--width", "64", "--buffer", "30000", "--json", out, "--markdown", md, "--figure", png,
         "--keep-maps", kept, "--seed", "2", "--gate-iterations", "300")
    data = json.loads(out.read_text())
    assert (data["width"], data["batch"], data["iterations"], data["experts"]) == (64, 1024, 60, 2)
    assert data["gate_iterations"] == 300
    assert (data["gate_knn"], data["gate_vote_power"]) == (5, 16.0)  # the default gate has a memory
    assert data["precision"] in ("bf16", "fp32")
    rows = {r["method"]: r for r in data["rows"]}
    assert set(rows) == {"ACE", "MACE", "Poker", "MACE + fallback", "MACE w/o gate memory", "ACE w/o refinement",
                         "MACE w/o refinement", "Poker w/o refinement"}
    # the map without its memory routes with the MLP alone: the same map and experts, fewer weights a query
    assert rows["MACE w/o gate memory"]["map_mb"] == rows["MACE"]["map_mb"]
    assert rows["MACE w/o gate memory"]["active_mb"] < rows["MACE"]["active_mb"]
    # the same maps without the keypoint refinement: the experts' poses, the same weights per query
    for name in ("ACE", "MACE", "Poker"):
        plain = rows[f"{name} w/o refinement"]
        assert plain["pct_refined"] == 0.0 and plain["map_mb"] == rows[name]["map_mb"] > rows[name]["landmarks_mb"] > 0
        assert plain["active_mb"] == rows[name]["active_mb"] and 0.0 <= rows[name]["pct_refined"] <= 100.0
    need = {"method", "experts", "map_mb", "active_mb", "mapping_s", "latency_ms_median", "median_t_cm", "median_r_deg",
            "pct_10cm_5deg", "pct_25cm_2deg", "pct_localized", "usage_max_over_min"}
    assert all(need <= r.keys() for r in rows.values())
    assert rows["ACE"]["experts"] == 1 and rows["MACE"]["experts"] == rows["Poker"]["experts"] == 2
    assert all(r["seed"] == 2 for r in rows.values())  # each row names its map's training seed
    # Poker runs both experts, MACE one plus the gate: same map, about twice the weights per query
    assert rows["MACE"]["map_mb"] == rows["Poker"]["map_mb"]
    assert rows["MACE"]["active_mb"] < rows["Poker"]["active_mb"] < 2.1 * rows["MACE"]["active_mb"]
    assert 0.0 <= rows["MACE"]["routing_accuracy"] <= 1.0 and rows["ACE"]["routing_accuracy"] is None
    # the fallback row: the same map, one expert per localized query, two per rejected one
    fb = rows["MACE + fallback"]
    assert fb["map_mb"] == rows["MACE"]["map_mb"] and 1.0 <= fb["experts_run_mean"] <= 2.0
    assert rows["MACE"]["experts_run_mean"] == 1.0 and rows["Poker"]["experts_run_mean"] == 2.0
    assert rows["MACE"]["active_mb"] <= fb["active_mb"] <= rows["Poker"]["active_mb"]
    assert fb["pct_localized"] >= rows["MACE"]["pct_localized"]
    assert "| Poker |" in md.read_text() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # MACE against each baseline query by query (bench.paired), over the same queries as the rows' medians
    paired = {(p["a"], p["b"]): p for p in data["paired"]}
    assert set(paired) == {("MACE", "ACE"), ("MACE", "Poker"), ("MACE w/o refinement", "ACE w/o refinement")}
    for (a, b), p in paired.items():
        assert p["queries"] == len(data["frames"][a]) == p["both"] + p["only_a"] + p["only_b"] + p["neither"]
        assert (p["median_t_cm_a"], p["median_t_cm_b"]) == (rows[a]["median_t_cm"], rows[b]["median_t_cm"])
    assert "## Query by query (paired)" in md.read_text()
    assert "K = 2, training seed 2)" in md.read_text()
    # --from-maps evaluates the kept maps again without mapping: the same rows, the map's own settings
    again = tmp_path / "again.json"
    mace("bench", "localization", tiny_scene, "--variants", "MACE", "--from-maps", kept, "--fallback", "0",
         "--json", again)
    data2 = json.loads(again.read_text())
    rows2 = {r["method"]: r for r in data2["rows"]}
    assert set(rows2) == {"MACE", "Poker", "MACE + fallback", "MACE w/o gate memory", "MACE w/o refinement",
                          "Poker w/o refinement"}
    assert (data2["width"], data2["iterations"], data2["experts"]) == (64, 60, 2)
    assert all(r["seed"] == 2 for r in rows2.values())  # the maps' seed, not the command line's default 0
    for name in ("MACE", "Poker"):
        assert {k: rows2[name][k] for k in ("map_mb", "mapping_s", "median_t_cm", "pct_localized")} == \
            {k: rows[name][k] for k in ("map_mb", "mapping_s", "median_t_cm", "pct_localized")}
    assert rows2["MACE + fallback"]["experts_run_mean"] == 1.0  # --fallback 0: the routed expert only
    with pytest.raises(AssertionError, match="no map file"):
        mace("bench", "localization", tiny_scene, "--variants", "ACE,MACE w/o decoder", "--from-maps", kept)


def test_map_keeps_landmarks_and_refinement_moves_a_perturbed_pose_toward_the_truth(k2_map, tiny_scene):
    """The map holds the mapping photos' triangulated keypoints; from a pose 25 cm / 0.7 deg off the truth,
    the query's own XFeat keypoints matched to them give a pose nearer the truth (real XFeat, real
    poselib). The tiny scene's 160x120 photos give ~50 landmarks a frame (the default town ~190), hence 20
    inliers here instead of the default 50."""
    from mace_engine.data import load_capture
    from mace_engine.data.images import load_frame_image
    from mace_engine.encoders.keypoints import KeypointDetector
    from mace_engine.localize.metrics import pose_errors
    from mace_engine.localize.refine import RefineConfig, refine_pose
    from mace_engine.model.mapfile import load_map

    m = load_map(k2_map)
    lm = m.landmarks
    assert lm is not None and len(lm) == m.stats["landmarks"] > 20 * len(m.scene["mapping_cameras"])
    assert len(lm.centres_F3) == len(m.scene["mapping_cameras"]) and lm.descriptors_LC.shape[1] == 64
    a = np.radians(0.7)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    det, errs = KeypointDetector(), []
    for f in load_capture(tiny_scene).split("test"):
        image, K = load_frame_image(f, m.short_side)
        prior = f.c2w_44.copy()
        prior[:3, :3] = prior[:3, :3] @ R
        prior[:3, 3] += [0.2, 0.1, -0.1]
        kp, desc = det(image)
        r = refine_pose(kp, desc.astype(np.float32), K, image.shape[1], image.shape[0], prior, lm,
                        RefineConfig(min_inliers=20))
        errs.append(pose_errors(f.c2w_44, r.c2w_44)[0] if r.c2w_44 is not None else np.inf)
    errs = np.array(errs)
    assert np.isfinite(errs).mean() >= 0.5, errs
    assert np.median(errs[np.isfinite(errs)]) < 0.6 * 0.245, errs


def test_no_refine_reports_the_experts_pose(k2_map, tiny_scene, tmp_path):
    """``--no-refine`` is the paper's MACE: no refinement record, and every localized pose is the expert's
    PnP pose; with refinement each frame records it, and a frame the refinement did not hold keeps
    exactly that pose."""
    rows = {}
    for extra in ((), ("--no-refine",)):
        out = tmp_path / "r.json"
        mace("eval", k2_map, tiny_scene, "--split", "test", "--json", out, *extra)
        rows[extra] = json.loads(out.read_text())["frames"]
    ref, scr = rows[()], rows[("--no-refine",)]
    assert all(f["refinement"] is None and f["timings_ms"]["refine"] == 0 for f in scr)
    assert all(f["refinement"] is not None for f, g in zip(ref, scr) if g["localized"] or g["inliers"] > 0)
    for f, g in zip(ref, scr):
        assert (f["expert"], f["inliers"]) == (g["expert"], g["inliers"])
        if f["refinement"] is not None and not f["refinement"]["refined"]:
            assert (f["localized"], f["c2w"]) == (g["localized"], g["c2w"])
        if f["refinement"] is not None and f["refinement"]["refined"]:
            assert f["localized"] and f["c2w"] != g["c2w"]
