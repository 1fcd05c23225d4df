"""meirl_atari.py and its engine variants/atari_variants.py (RSSM maths, shaping, data layout, smoke
runs, bad input) and the PPO expert."""

import csv
import importlib.util
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import atari_nets as an
import meirl_atari as ma
from conftest import ROOT

sys.path.insert(0, str(ROOT / "variants"))
import atari_variants as av  # noqa: E402


def load_script(name, folder="scripts"):
    """The script folder/name.py as a module; a study's script lives in its folder,
    studies/atari/<study>."""
    spec = importlib.util.spec_from_file_location(name, ROOT / folder / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look the module up while the file runs
    spec.loader.exec_module(module)
    return module


atari_expert = importlib.import_module("atari_expert")
atari_results = load_script("atari_results")


def tiny_args(**kw):
    return av.resolve(av.Args(preset="tiny", **kw))


def write_demos(path, game="SpaceInvaders", n_actions=6, n=2, T=30, shape=(64, 64), seed=0,
                pipeline=ma.OBS_PIPELINE, reward=0.0):
    """n demonstration files of T steps; file i scores reward * (i + 1) per step."""
    path.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    extra = {} if pipeline is None else dict(obs_pipeline=np.str_(pipeline))
    for i in range(n):
        np.savez_compressed(
            path / f"traj_{i:02d}.npz",
            frames=rng.integers(0, 255, (T + 1, *shape), dtype=np.uint8),
            actions=rng.integers(0, n_actions, T), rewards=np.full(T, reward * (i + 1), np.float32),
            terminated=np.bool_(i == 0), game=np.str_(game), n_actions=np.int64(n_actions), **extra)
    return path


# ---------------------------------------------------------------- preprocessing
def test_preprocess_matches_expert_and_shape():
    frame = np.random.default_rng(0).integers(0, 256, (210, 160), dtype=np.uint8)
    out = ma.preprocess(frame)
    assert out.shape == (64, 64) and out.dtype == np.uint8
    np.testing.assert_array_equal(out, atari_expert.preprocess(frame))
    # area interpolation keeps a constant image constant (a nearest/strided resize would too, but
    # this also catches a float / 0..1 output)
    assert (ma.preprocess(np.full((210, 160), 77, np.uint8)) == 77).all()


# ---------------------------------------------------------------- RSSM maths
def has_grad_through(sample_fn):
    logits = torch.randn(3, 4, 5, requires_grad=True)
    out = (sample_fn(logits) * torch.randn(3, 4, 5)).sum()
    if not out.requires_grad:
        return False
    out.backward()
    return logits.grad is not None and logits.grad.abs().sum() > 0


def test_straight_through_sample_is_one_hot_with_gradient():
    torch.manual_seed(0)
    s = an.straight_through_sample(torch.randn(7, 32, 32))
    assert s.shape == (7, 32, 32)
    assert torch.allclose(s.sum(-1), torch.ones(7, 32))
    # forward value one-hot (up to p - sg(p) rounding)
    assert torch.allclose(s, s.round(), atol=1e-6)
    assert has_grad_through(an.straight_through_sample)
    # planted failure: a plain one-hot sample has no gradient, and the check says so
    hard = lambda lg: F.one_hot(torch.distributions.Categorical(logits=lg).sample(),
                                lg.shape[-1]).float()
    assert not has_grad_through(hard)


def make_rssm(n_actions=3, embed=10, stoch=4, discrete=5, rec=8, dense=6, hidden=7):
    torch.manual_seed(0)
    return an.RSSM(n_actions, embed, stoch, discrete, rec, dense, hidden)


def test_rssm_shapes_and_gradients_flow_through_latents():
    rssm = make_rssm()
    T, B = 6, 2
    embed = torch.randn(T, B, 10, requires_grad=True)
    acts = F.one_hot(torch.randint(0, 3, (T, B)), 3).float()
    first = torch.zeros(T, B, dtype=torch.bool)
    first[0] = True
    h, z, post, prior = rssm.observe(embed, acts, first)
    assert h.shape == (T, B, 8) and z.shape == (T, B, 20)
    assert post.shape == prior.shape == (T, B, 4, 5)
    assert rssm.feature_dim == 8 + 20
    assert torch.allclose(z.view(T, B, 4, 5).sum(-1), torch.ones(T, B, 4))
    # a loss on the last latent reaches the first embedding: through z_0 (straight-through) and the
    # GRU
    (z[-1] * torch.randn(B, 20)).sum().backward()
    assert embed.grad[0].abs().sum() > 0
    assert all(p.grad is not None for p in rssm.gru.parameters())


def test_layernorm_gru_update_bias():
    cell = an.LayerNormGRUCell(3, 4)
    assert cell.update_bias == -1.0
    # with all pre-activations zero the update gate is sigmoid(-1): h' = 0.269 cand + 0.731 h
    torch.nn.init.zeros_(cell.linear.weight)
    h = torch.ones(1, 4)
    assert torch.allclose(cell(torch.zeros(1, 3), h), (1 - torch.sigmoid(torch.tensor(-1.0))) * h)


def test_is_first_resets_state_inside_a_sequence():
    rssm = make_rssm()
    T, B, k = 5, 1, 3
    acts = F.one_hot(torch.randint(0, 3, (T, B)), 3).float()
    tail = torch.randn(T - k, B, 10)

    def h_at_k(prefix_seed, reset):
        torch.manual_seed(prefix_seed)
        embed = torch.cat([torch.randn(k, B, 10) * 3, tail])
        first = torch.zeros(T, B, dtype=torch.bool)
        first[0] = True
        first[k] = reset
        h, _, post, _ = rssm.observe(embed, acts, first)
        return h[k], post[k]

    h1, p1 = h_at_k(1, True)
    h2, p2 = h_at_k(2, True)
    assert torch.allclose(h1, h2) and torch.allclose(p1, p2)
    # the state right after a reset is the GRU applied to zeros, whatever came before
    h0 = rssm.recurrent_step(*rssm.initial(1), torch.zeros(1, 3))
    assert torch.allclose(h1, h0)
    # planted failure: without is_first the prefix leaks into h_k
    h1n, _ = h_at_k(1, False)
    h2n, _ = h_at_k(2, False)
    assert not torch.allclose(h1n, h2n)


def hand_kl(p, q):
    return float(np.sum(p * (np.log(p) - np.log(q))))


def test_kl_balancing_against_hand_computation():
    a_post, a_prior = np.array([2.0, -1.0, 0.5]), np.array([-0.5, 1.0, 0.0])
    p, q = np.exp(a_post) / np.exp(a_post).sum(), np.exp(a_prior) / np.exp(a_prior).sum()
    kl = hand_kl(p, q)
    post = torch.tensor(a_post, requires_grad=True)
    prior = torch.tensor(a_prior, requires_grad=True)
    assert np.isclose(ma.categorical_kl(post[None, None], prior[None, None]).item(), kl)
    alpha = 0.8
    loss, kl_value = ma.kl_balanced_loss(post[None, None], prior[None, None], alpha, free_nats=0.0)
    loss.backward()
    assert np.isclose(loss.item(), kl) and np.isclose(kl_value.item(), kl)
    # d KL(p||q) / d prior-logits = q - p ; the prior gets weight alpha
    np.testing.assert_allclose(prior.grad.numpy(), alpha * (q - p), rtol=1e-6)
    # d KL(p||q) / d post-logits = p * (log p - log q - KL) ; the posterior gets weight 1 - alpha
    np.testing.assert_allclose(post.grad.numpy(), (1 - alpha) * p * (np.log(p) - np.log(q) - kl),
                               rtol=1e-6)
    # planted failure: the swapped weighting (0.2 on the prior) is told apart by the same check
    prior2 = torch.tensor(a_prior, requires_grad=True)
    ma.kl_balanced_loss(torch.tensor(a_post)[None, None], prior2[None, None],
                        0.2, 0.0)[0].backward()
    assert not np.allclose(prior2.grad.numpy(), alpha * (q - p), rtol=1e-3)


def test_free_nats_apply_to_the_averaged_kl():
    post = torch.tensor([[[2.0, -1.0]], [[0.0, 0.0]]], requires_grad=True)  # KL > 1 and KL = 0
    prior = torch.tensor([[[-2.0, 1.0]], [[0.0, 0.0]]], requires_grad=True)
    kls = ma.categorical_kl(post, prior)
    assert kls[0] > 2.0 and kls[1].abs() < 1e-9
    loss, mean = ma.kl_balanced_loss(post, prior, 0.8, free_nats=1.0)
    assert np.isclose(mean.item(), kls.mean().item())  # averaged over the batch first, then clipped
    assert np.isclose(loss.item(), max(kls.mean().item(), 1.0))
    big = ma.kl_balanced_loss(post, prior, 0.8, free_nats=10.0)[0]
    assert np.isclose(big.item(), 10.0)
    big.backward()
    # under free nats: no gradient
    assert post.grad.abs().sum() == 0 and prior.grad.abs().sum() == 0


def test_free_nats_per_step_clip_each_step():
    # the batch of test_free_nats_apply_to_the_averaged_kl: one step above 1 nat, one at 0, mean
    # under 1.7
    post = torch.tensor([[[2.0, -1.0]], [[0.0, 0.0]]], requires_grad=True)
    prior = torch.tensor([[[-2.0, 1.0]], [[0.0, 0.0]]], requires_grad=True)
    kls = ma.categorical_kl(post, prior).detach()
    free = float(kls.mean()) + 0.1  # above the batch average, below the first step's KL
    loss, mean = av.kl_balanced_loss(post, prior, 0.8, free_nats=free, per_step=True)
    assert np.isclose(mean.item(), kls.mean().item())
    # step 0 kept, step 1 clipped to the free nats
    assert np.isclose(loss.item(), (kls[0].item() + free) / 2)
    loss.backward()
    # the step above passes gradient, the step under passes none
    assert prior.grad[0].abs().sum() > 0 and post.grad[0].abs().sum() > 0
    assert prior.grad[1].abs().sum() == 0 and post.grad[1].abs().sum() == 0
    # planted failure: clipping the batch average at the same free nats passes no gradient at all
    post.grad, prior.grad = None, None
    av.kl_balanced_loss(post, prior, 0.8, free_nats=free)[0].backward()
    assert post.grad.abs().sum() == 0 and prior.grad.abs().sum() == 0


def test_free_nats_on_the_posterior_only_leave_the_prior_its_gradient():
    post = torch.tensor([[[2.0, -1.0]], [[0.0, 0.0]]], requires_grad=True)
    prior = torch.tensor([[[-2.0, 1.0]], [[0.0, 0.0]]], requires_grad=True)
    kls = ma.categorical_kl(post, prior).detach()
    loss, _ = av.kl_balanced_loss(post, prior, 0.8, free_nats=10.0, clip_prior=False)
    # the prior's term is not clipped
    assert np.isclose(loss.item(), 0.8 * kls.mean().item() + 0.2 * 10.0)
    loss.backward()
    assert prior.grad[0].abs().sum() > 0  # the prior learns under any free nats
    # the posterior's term is under the free nats: no pull to the prior
    assert post.grad.abs().sum() == 0


def test_prior_gets_gradient_on_every_update():
    # a tiny world model trained on random sequences: with the defaults (Dreamer-v2 Atari: free
    # nats 0, KL scale 0.1) the prior's gradient is non-zero on every update
    def prior_norms(**kw):
        torch.manual_seed(0)
        wm = ma.WorldModel(6, tiny_args())
        opt = torch.optim.Adam(wm.parameters(), lr=ma.WM_LR, eps=1e-5)
        rng = np.random.default_rng(0)
        buf = ma.SequenceBuffer(200)
        for t in range(200):
            buf.add(rng.integers(0, 255, (64, 64), dtype=np.uint8), int(rng.integers(6)),
                    t % 50 == 0, t % 50 == 49)
        norms = []
        for _ in range(8):
            b = {k: torch.as_tensor(v) for k, v in buf.sample_sequences(2, 6, rng).items()}
            norms.append(ma.world_model_step(wm, opt, b, b, 6, **kw)[1]["prior_grad_norm"])
        return norms

    assert min(prior_norms()) > 0
    # planted failure: free nats 1.0 on the averaged KL (the paper table's setting) starves the
    # prior here
    table = lambda post, prior: ma.kl_balanced_loss(post, prior, 0.8, 1.0)  # noqa: E731
    assert min(prior_norms(kl_loss=table, kl_scale=1.0)) == 0


# ---------------------------------------------------------------- shaping and discriminator
def test_shaped_reward_and_discriminator_identities():
    R, phi_s, phi_n = torch.tensor([1.0, 0.5]), torch.tensor([0.2, -0.3]), torch.tensor([2.0, 4.0])
    done = torch.tensor([0.0, 1.0])
    f = ma.shaped_reward_f(R, phi_s, phi_n, done, 0.9)
    # terminal drops phi(s')
    assert torch.allclose(f, torch.tensor([1.0 + 0.9 * 2.0 - 0.2, 0.5 + 0.3]))
    pi = torch.tensor([0.3, 0.6])
    logit = ma.airl_logit(f, pi.log())
    D = f.exp() / (f.exp() + pi)
    assert torch.allclose(torch.sigmoid(logit), D)
    assert torch.allclose(logit, D.log() - (1 - D).log())  # the policy reward log D - log(1 - D)
    # cross-entropy: expert labelled 1, policy labelled 0
    loss = ma.discriminator_loss(torch.tensor([3.0]), torch.tensor([-3.0]))
    assert np.isclose(loss.item(), 2 * np.log1p(np.exp(-3.0)), rtol=1e-6)
    assert ma.discriminator_loss(torch.tensor([-3.0]), torch.tensor([3.0])) > loss


def test_latent_f_uses_the_rssm_prior_expectation():
    rssm = make_rssm()
    shaping = ma.LatentShaping(rssm.feature_dim, 3, 8, 1)
    h, z = torch.randn(2, 8), an.straight_through_sample(torch.randn(2, 4, 5)).flatten(1).detach()
    feat, a, done = torch.cat([h, z], -1), torch.tensor([0, 2]), torch.zeros(2)
    nxt = ma.prior_next_features(rssm, h, z, F.one_hot(a, 3).float(), 5)
    assert nxt.shape == (5, 2, rssm.feature_dim)
    assert torch.allclose(nxt[0, :, :8], rssm.recurrent_step(h, z, F.one_hot(a, 3).float()))
    torch.manual_seed(0)
    p = dict(feat=feat, h=h, z=z, a=a, done=done)
    f = ma.latent_f(shaping, rssm, p, 3, k=4000)
    # exact expectation for a potential linear in z: E[phi] = phi evaluated at the prior's mean
    lin = ma.LatentShaping(rssm.feature_dim, 3, 8, 0)
    torch.manual_seed(0)
    f_lin = ma.latent_f(lin, rssm, p, 3, k=4000)
    with torch.no_grad():
        h2 = rssm.recurrent_step(h, z, F.one_hot(a, 3).float())
        mean_feat = torch.cat([h2, rssm.prior_logits(h2).softmax(-1).flatten(1)], -1)
        exact = (lin.R(feat).gather(-1, a[:, None]).squeeze(-1)
                 + ma.GAMMA * lin.phi(mean_feat).squeeze(-1) - lin.phi(feat).squeeze(-1))
    assert torch.allclose(f_lin, exact, atol=0.02)
    assert f.shape == (2,)


# ---------------------------------------------------------------- data layout
def test_sequence_buffer_layout_stacks_and_transitions():
    buf = ma.SequenceBuffer(10)
    for t in range(4):  # episode A: rows 0..3, terminal at 3
        buf.add(np.full((64, 64), t, np.uint8), t, t == 0, t == 3)
    for t in range(3):  # episode B: rows 4..6
        buf.add(np.full((64, 64), 10 + t, np.uint8), t, t == 0, False)
    st = av.stacked(buf, np.array([1, 5]), 4)
    assert st.shape == (2, 4, 64, 64)
    assert st[0, :, 0, 0].tolist() == [0, 0, 0, 1]  # repeats the episode's first frame
    assert st[1, :, 0, 0].tolist() == [10, 10, 10, 11]  # never reaches back into episode A
    rows = av.sample_transitions(buf, 200, np.random.default_rng(0))
    assert not buf.is_first[(rows + 1) % 10].any() and 3 not in rows
    seq = buf.sample_sequences(5, 4, np.random.default_rng(1))
    assert seq["obs"].shape == (4, 5, 64, 64) and seq["is_first"][0].all()


def test_sequence_buffer_wraps_around():
    buf = ma.SequenceBuffer(5)
    for t in range(8):
        buf.add(np.full((64, 64), t, np.uint8), 0, t == 0, False)
    seq = buf.sample_sequences(20, 5, np.random.default_rng(0))
    assert (seq["obs"][:, :, 0, 0].T == np.arange(3, 8)).all()  # oldest to newest, in order
    # the oldest stored row has no history left: stacks stop there instead of wrapping to the newest
    assert av.stacked(buf, np.array([3]), 3)[0, :, 0, 0].tolist() == [3, 3, 3]


def test_load_demos_layout(tmp_path):
    d = write_demos(tmp_path / "d", T=5, n=2)
    buf = an.load_demos(d, "SpaceInvaders", 6, 2)
    assert buf.size == 12
    assert buf.is_first.nonzero()[0].tolist() == [0, 6]
    assert buf.is_terminal.nonzero()[0].tolist() == [5]  # only trajectory 0 ends by termination
    raw = np.load(d / "traj_00.npz")
    assert buf.prev_action[1:6].tolist() == raw["actions"].tolist()


def test_paper_preset_sizes():
    args = ma.resolve(ma.Args(preset="paper"))
    wm = ma.WorldModel(6, args)
    assert wm.encoder.out_dim == 1536  # 48-96-192-384 channels on 2x2
    assert wm.rssm.feature_dim == 600 + 32 * 32
    assert wm.decoder(torch.zeros(1, wm.rssm.feature_dim)).shape == (1, 64, 64)
    assert (args.batch_size, args.sequence_length, args.total_timesteps) == (16, 50, 100_000)


# ---------------------------------------------------------------- smoke runs
@pytest.mark.parametrize("method", ["meirl", "cnn-airl"])
def test_smoke_run(tmp_path, method):
    demos = write_demos(tmp_path / "demos")
    run = tmp_path / "run"
    rc = av.cli(["--preset", "tiny", "--method", method, "--demo-dir", str(demos),
                 "--num-expert-trajs", "2", "--run-dir", str(run), "--eval-max-steps", "30"])
    assert rc == 0
    rows = (run / "eval.csv").read_text().splitlines()
    assert rows[0].startswith("global_step") and rows[-1].startswith("48,")
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck["global_step"] == 48 and ck["buffer"]["size"] == 49  # 48 steps + the first frame
    assert ("wm" in ck) == (method == "meirl")
    summary = json.loads((run / "summary.json").read_text())
    # first update at step 16 opens the window: 32 steps holding 4 updates
    assert (summary["global_step"] == 48 and summary["learning_steps"] == 32
            and summary["learning_updates"] == 4)
    assert summary["learning_sps_wall"] > 0 and summary["learning_sps_cpu"] > 0
    # the results collector puts the run next to the paper's row
    paper = tmp_path / "paper.csv"
    paper.write_text("table,setting,env_id,num_expert_trajs,method,mean,std,env_steps\n"
                     "atari,stochastic,ALE/SpaceInvaders-v5,10,Ours,323.0,181.5,400000\n"
                     "atari,stochastic,ALE/SpaceInvaders-v5,10,CNN-AIRL,148.0,73.2,400000\n")
    atari_results.main(atari_results.Args(throughput=[str(run)], returns=[str(run)],
                                          paper_csv=str(paper), out_dir=str(tmp_path / "res")))
    ret = [r for r in (tmp_path / "res" / "returns.csv").read_text().splitlines()
           if "preset tiny" in r]
    assert len(ret) == 1 and ret[0].split(",")[3] == "192"  # 48 agent steps = 192 frames
    assert (("323.0" in ret[0]) == (method == "meirl")
            and ("148.0" in ret[0]) == (method == "cnn-airl"))
    assert "tiny" in (tmp_path / "res" / "throughput.csv").read_text()


@pytest.mark.parametrize("method, default", [("meirl", "f"), ("cnn-airl", "soft-logit")])
def test_each_method_has_its_own_policy_reward_unless_one_is_named(tmp_path, method, default):
    assert tiny_args(method=method).policy_reward == default
    assert tiny_args(method=method, policy_reward="logit").policy_reward == "logit"
    run = tmp_path / "run"
    argv = ["--preset", "tiny", "--method", method,
            "--demo-dir", str(write_demos(tmp_path / "demos")), "--num-expert-trajs", "2",
            "--run-dir", str(run), "--eval-max-steps", "10", "--eval-every", "32"]
    assert av.cli(argv + ["--total-timesteps", "32"]) == 0
    assert json.loads((run / "args.json").read_text())["policy_reward"] == default
    # a run at its default resumes at its default
    assert av.cli(argv + ["--total-timesteps", "48", "--resume"]) == 0


@pytest.mark.parametrize("flags", [["--policy-reward", "logit", "--disc-negatives", "replay"],
                                   ["--policy-reward", "f"]])
def test_smoke_run_literal_reward_and_replay_negatives(tmp_path, flags):
    demos = write_demos(tmp_path / "demos")
    run = tmp_path / "run"
    assert av.cli(["--preset", "tiny", "--demo-dir", str(demos), "--num-expert-trajs", "2",
                   "--run-dir", str(run), "--eval-max-steps", "10", "--total-timesteps", "32",
                   "--eval-every", "32", *flags]) == 0
    assert json.loads((run / "args.json").read_text())["policy_reward"] == flags[1]


def test_run_info_records_the_score_of_the_demonstrations_used(tmp_path):
    demos = write_demos(tmp_path / "demos", n=3, reward=1.0)  # scores 30, 60, 90
    run = tmp_path / "run"
    assert ma.cli(["--preset", "tiny", "--demo-dir", str(demos), "--num-expert-trajs", "2",
                   "--run-dir", str(run), "--eval-max-steps", "5", "--total-timesteps", "24",
                   "--eval-every", "24"]) == 0
    info = json.loads((run / "run_info.json").read_text())
    assert info["demo_return_mean"] == 45.0  # the first two files only; all three would give 60
    assert info["command"][0] and info["cpu_capability"]


@pytest.mark.parametrize("wm_updates,disc_updates", [(1, 1), (3, 2)])
def test_extra_world_model_and_discriminator_steps(tmp_path, wm_updates, disc_updates):
    # 48 tiny steps hold 5 updates (steps 16, 24, ..., 48); each takes --wm-updates Adam steps of
    # the RSSM and --disc-updates of D
    demos = write_demos(tmp_path / "demos")
    run = tmp_path / "run"
    assert av.cli(["--preset", "tiny", "--demo-dir", str(demos), "--num-expert-trajs", "2",
                   "--run-dir", str(run), "--eval-max-steps", "5", "--wm-updates", str(wm_updates),
                   "--disc-updates", str(disc_updates)]) == 0
    ck = torch.load(run / "checkpoint.pt", weights_only=False)

    def adam_steps(opt_state):
        return {int(v["step"]) for v in opt_state["state"].values()}

    assert adam_steps(ck["wm_opt"]) == {5 * wm_updates}
    assert adam_steps(ck["disc_opt"]) == {5 * disc_updates}
    assert adam_steps(ck["q_opt"]) == {5}


def test_soft_logit_is_logit_at_one_more_temperature():
    # the soft value of discrete SAC: reward f - log pi at alpha equals reward f at alpha + 1, for
    # every state
    torch.manual_seed(0)
    logp = torch.randn(6, 4).log_softmax(-1)
    f = torch.randn(6, 4)
    alpha = 0.2
    literal = (logp.exp() * (ma.airl_logit(f, logp) - alpha * logp)).sum(-1)
    soft = (logp.exp() * (f - (alpha + 1.0) * logp)).sum(-1)
    once = (logp.exp() * (f - alpha * logp)).sum(-1)
    torch.testing.assert_close(literal, soft)
    # planted: counting the entropy once is a different objective
    assert (literal - once).abs().min() > 1e-3


def test_resume_continues(tmp_path):
    demos = write_demos(tmp_path / "demos")
    run = tmp_path / "run"
    base = ["--preset", "tiny", "--demo-dir", str(demos), "--num-expert-trajs", "2",
            "--run-dir", str(run), "--eval-max-steps", "10"]
    assert ma.cli(base + ["--total-timesteps", "24", "--eval-every", "24"]) == 0
    assert torch.load(run / "checkpoint.pt", weights_only=False)["global_step"] == 24
    assert ma.cli(base + ["--total-timesteps", "40", "--eval-every", "24", "--resume"]) == 0
    assert torch.load(run / "checkpoint.pt", weights_only=False)["global_step"] == 40
    steps = [r.split(",")[0] for r in (run / "eval.csv").read_text().splitlines()[1:]]
    assert steps == ["24", "40"]
    # resuming with another method (through the engine) is refused in one line
    assert av.cli(base + ["--total-timesteps", "56", "--method", "cnn-airl", "--resume"]) == 2


def test_eta_counts_from_the_first_update():
    assert ma.eta_text(500, 100_000, None, None) == "ETA after the first update"
    assert ma.eta_text(1600, 100_000, 1600, 10.0, now=20.0) == "ETA after the first update"
    # 1000 steps in 50 s since the first update: 20 steps/s, 97,400 steps left -> 81 min
    assert ma.eta_text(2600, 100_000, 1600, 10.0, now=60.0) == "ETA 81 min"


# ---------------------------------------------------------------- bad input
def one_line_error(capsys, argv, cli=ma.cli):
    rc = cli(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("error:") and "\n" not in err, err
    return err


def test_bad_input_one_line(tmp_path, capsys):
    good = write_demos(tmp_path / "si")
    for flag, value in (("--game", "Pong"), ("--method", "gail"), ("--disc-negatives", "old"),
                        ("--policy-reward", "log-d"), ("--preset", "huge")):
        err = one_line_error(capsys, ["--preset", "tiny", flag, value], av.cli)
        assert flag in err and value in err and "invalid choice" in err, err
    assert "--method" in one_line_error(capsys, ["--method", "cnn-airl"])  # the engine's flag only
    assert "--no-such-flag" in one_line_error(capsys, ["--no-such-flag", "1"])
    # built from Python, past the parser
    with pytest.raises(ma.UsageError, match="unknown --game 'Pong'"):
        ma.resolve(ma.Args(game="Pong"))
    with pytest.raises(ma.UsageError, match="unknown --method 'gail'"):
        av.resolve(av.Args(method="gail"))
    assert "--wm-updates" in one_line_error(capsys, ["--wm-updates", "0", "--preset", "tiny"],
                                            av.cli)
    bz = write_demos(tmp_path / "bz", game="BattleZone", n_actions=18)
    err = one_line_error(capsys, ["--preset", "tiny", "--demo-dir", str(bz),
                                  "--num-expert-trajs", "2", "--run-dir", str(tmp_path / "r1")])
    assert "BattleZone" in err and "SpaceInvaders" in err
    odd = write_demos(tmp_path / "odd", shape=(84, 84))
    assert "64, 64" in one_line_error(capsys, ["--preset", "tiny", "--demo-dir", str(odd),
                                               "--num-expert-trajs", "2",
                                               "--run-dir", str(tmp_path / "r2")])
    assert "holds 2" in one_line_error(capsys, ["--preset", "tiny", "--demo-dir", str(good),
                                                "--run-dir", str(tmp_path / "r3")])
    assert "no traj_" in one_line_error(capsys, ["--preset", "tiny",
                                                 "--demo-dir", str(tmp_path / "none")])
    # a non-empty run dir is never overwritten without --resume
    used = tmp_path / "used"
    used.mkdir()
    (used / "eval.csv").write_text("keep\n")
    assert "already holds a run" in one_line_error(capsys, ["--preset", "tiny",
                                                            "--demo-dir", str(good),
                                                            "--num-expert-trajs", "2",
                                                            "--run-dir", str(used)])
    assert (used / "eval.csv").read_text() == "keep\n"
    # planted failure: a good command passes the same helper's rc check only when it really fails
    with pytest.raises(AssertionError):
        one_line_error(capsys, ["--preset", "tiny", "--demo-dir", str(good),
                                "--num-expert-trajs", "2", "--run-dir", str(tmp_path / "ok"),
                                "--total-timesteps", "16", "--eval-every", "16",
                                "--eval-max-steps", "5"])


@pytest.mark.parametrize("script", ["meirl_atari.py", "variants/atari_variants.py"])
def test_bad_game_exit_status_subprocess(script):
    p = subprocess.run([sys.executable, script, "--game", "Pong"], cwd=ROOT, capture_output=True,
                       text=True)
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "invalid choice: 'Pong'" in p.stderr, p.stderr


def test_expert_bad_game_one_line(capsys):
    assert atari_expert.cli(["--game", "Pong"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error:") and "--game" in err and "Pong" in err and "\n" not in err, err
    with pytest.raises(ma.UsageError, match="unknown game"):
        atari_expert.main(atari_expert.Args(game="Pong"))


# ---------------------------------------------------------------- expert script
def test_expert_script_trains_ships_and_demos_load(tmp_path):
    out = tmp_path / "experts"
    args = atari_expert.Args(game="SpaceInvaders", total_timesteps=32, num_envs=2, num_steps=8,
                             update_epochs=1, num_trajectories=2, max_trajectory_steps=20,
                             run_dir=str(tmp_path / "run"), out_dir=str(out), ship=True)
    atari_expert.main(args)
    man = json.loads((out / "manifest.json").read_text())["SpaceInvaders"]
    assert man["agent_steps"] == 32 and man["num_trajectories"] == 2 and len(man["returns"]) == 2
    assert man["observation_pipeline"] == ma.OBS_PIPELINE and man["args"]["total_timesteps"] == 32
    assert man["paper_expert_return"] == [445.5, 129.0]
    weights = torch.load(out / "SpaceInvaders-v5" / "ppo_agent.pt")
    assert weights["actor.weight"].shape == (6, 256)
    buf = an.load_demos(out / "SpaceInvaders-v5", "SpaceInvaders", 6, 2)
    assert buf.size == sum(man["trajectory_lengths"]) + 2
    # shipped trajectories are not overwritten by a second run
    with pytest.raises(ma.UsageError, match="pass --resume"):
        atari_expert.main(args)


# ---------------------------------------------------------------- latent-discriminator probe
probe = load_script("probe_latent_disc", "studies/atari/latent_discriminator")


def test_probe_classifier_separates_only_separable_inputs():
    g = torch.Generator().manual_seed(0)
    same_a, same_e = torch.randn(600, 8, generator=g), torch.randn(600, 8, generator=g)
    apart = torch.randn(600, 8, generator=g) + 2.0
    chance, _ = probe.held_out_bce(same_a, same_e, 32, 1, 300, 3e-3, 0)
    separable, separable_train = probe.held_out_bce(same_a, apart, 32, 1, 300, 3e-3, 0)
    assert chance > 1.3 and separable < 0.3 and separable_train < 0.3, (chance, separable)


def test_probe_runs_on_a_tiny_meirl_run_and_refuses_bad_input(tmp_path, capsys):
    demos = write_demos(tmp_path / "demos")
    run = tmp_path / "run"
    assert ma.cli(["--preset", "tiny", "--demo-dir", str(demos), "--num-expert-trajs", "2",
                   "--run-dir", str(run), "--eval-max-steps", "5"]) == 0
    before = (run / "checkpoint.pt").read_bytes()
    out = tmp_path / "probe.csv"
    assert probe.cli(["--run-dir", str(run), "--out", str(out), "--extra-wm-updates", "0", "2",
                      "--probe-batches", "1", "--classifier-steps", "3"]) == 0
    # progress: the updates towards each probe point, then each probe
    printed = capsys.readouterr().out
    assert ("world-model update 2/2, ETA 0 min" in printed
            and "probe 2/2: 4 classifiers x 3 steps" in printed)
    rows = out.read_text().splitlines()
    assert (rows[0].startswith("extra_wm_updates")
            and [r.split(",")[0] for r in rows[1:]] == ["0", "2"])
    assert (run / "checkpoint.pt").read_bytes() == before  # the run is only read
    # never overwrites without --force
    assert probe.cli(["--run-dir", str(run), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert probe.cli(["--run-dir", str(run), "--out", str(tmp_path / "p3.csv"),
                      "--demo-dir", str(tmp_path / "none")]) == 2
    assert "no traj_" in capsys.readouterr().err  # --demo-dir overrides the run's demonstrations
    cnn = tmp_path / "cnn"
    assert av.cli(["--preset", "tiny", "--method", "cnn-airl", "--demo-dir", str(demos),
                   "--num-expert-trajs", "2", "--run-dir", str(cnn), "--eval-max-steps", "5",
                   "--total-timesteps", "24", "--eval-every", "24"]) == 0
    capsys.readouterr()
    assert probe.cli(["--run-dir", str(cnn), "--out", str(tmp_path / "p2.csv")]) == 2
    assert "cnn-airl run" in capsys.readouterr().err


def test_probe_trajectory_split_holds_out_whole_demonstrations(tmp_path):
    demos = an.load_demos(write_demos(tmp_path / "d", n=5, T=20), "SpaceInvaders", 6, 5)
    agent = ma.SequenceBuffer(30_000)
    for t in range(26_000):
        agent.add(np.full((64, 64), t % 251, np.uint8), t % 6, t % 1000 == 0, False)
    a_tr, a_te, e_tr, e_te = probe.split_buffers(agent, demos)
    # 4 whole demonstrations train, the fifth is held out
    assert (e_tr.size, e_te.size) == (4 * 21, 21)
    assert e_tr.is_first[: e_tr.size].sum() == 4 and e_te.is_first[0]
    assert (a_tr.size, a_te.size) == (21_000, 5_000)  # block 4 of 0..5 (rows 20k-25k) is held out
    assert (a_te.is_first[0]
            and (a_te.obs[: a_te.size, 0, 0] == np.arange(20_000, 25_000) % 251).all())


def test_results_collector_summarises_discriminator_loss(tmp_path):
    log = tmp_path / "progress.csv"
    log.write_text("global_step,disc_loss,entropy\n100,,\n5000,1.0,1.5\n10000,2.0,1.5\n"
                   "15000,0.5,1.0\n")
    atari_results.main(atari_results.Args(disc_bce=[str(log)], bce_windows=(0, 10_000, 20_000),
                                          out_dir=str(tmp_path / "res")))
    rows = (tmp_path / "res" / "disc_bce.csv").read_text().splitlines()
    # the row without a loss is skipped
    assert rows[1].split(",")[1:] == ["0-10000", "2", "1.5", "2.0", "1.5"]
    assert rows[2].split(",")[1:] == ["10000-20000", "1", "0.5", "0.5", "1.0"]


def test_random_baseline_script_is_seeded_and_refuses_bad_input(tmp_path, capsys):
    rb = load_script("atari_random")
    args = dict(games=("SpaceInvaders",), episodes=2, max_steps=300)
    one = rb.main(rb.Args(out=str(tmp_path / "a.csv"), **args))
    two = rb.main(rb.Args(out=str(tmp_path / "b.csv"), **args))
    assert one == two and one[0]["episodes"] == 2  # the same seed gives the same episodes
    assert (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()
    with pytest.raises(SystemExit) as e:
        rb.main(rb.Args(games=("Pong",), out=str(tmp_path / "c.csv")))
    assert (e.value.code == 2 and "Pong" in capsys.readouterr().err
            and not (tmp_path / "c.csv").exists())
    with pytest.raises(SystemExit) as e:
        # an existing table is kept without --force
        rb.main(rb.Args(out=str(tmp_path / "a.csv"), **args))
    assert e.value.code == 2 and "--force" in capsys.readouterr().err
    assert (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()
    assert rb.main(rb.Args(out=str(tmp_path / "a.csv"), force=True, **args)) == one


@pytest.mark.parametrize("game,n_actions", [("SpaceInvaders", 6), ("BattleZone", 18)])
def test_shipped_atari_expert_matches_its_manifest(game, n_actions):
    entry = json.loads((ROOT / "experts" / "atari" / "manifest.json").read_text())[game]
    gdir = ROOT / "experts" / "atari" / f"{game}-v5"
    buf = an.load_demos(gdir, game, n_actions, entry["num_trajectories"])
    assert buf.size == sum(entry["trajectory_lengths"]) + entry["num_trajectories"]
    returns = [float(np.load(gdir / f"traj_{i:02d}.npz")["rewards"].sum())
               for i in range(entry["num_trajectories"])]
    assert returns == entry["returns"] and np.isclose(np.mean(returns), entry["return_mean"])
    assert (gdir / "ppo_agent.pt").exists() and entry["observation_pipeline"] == ma.OBS_PIPELINE


def test_results_collector_seed_table(tmp_path):
    paths = []
    for i, vals in enumerate([(100, 200, 300, 400), (0, 100, 200, 200)]):
        p = tmp_path / f"e{i}.csv"
        p.write_text("global_step,frames,wall_s,return_mean,return_std,returns\n"
                     + "".join(f"{(k + 1) * 10},{(k + 1) * 40},1,{v},0,{v}\n"
                               for k, v in enumerate(vals)))
        paths.append(f"A={p}")
    atari_results.main(atari_results.Args(seed_table=paths, out_dir=str(tmp_path / "res")))
    row = (tmp_path / "res" / "seed_table.csv").read_text().splitlines()[1].split(",")
    # last evaluations 400 and 200; last-three means 300 and 166.7
    assert row[:7] == ["A", "2", "40", "300.0", "100.0", "233.3", "66.7"]
    with pytest.raises(SystemExit):
        atari_results.main(atari_results.Args(seed_table=[paths[0].partition("=")[2]],
                                              out_dir=str(tmp_path / "res")))


def test_results_collector_seed_table_gives_the_best_evaluation_at_n_games(tmp_path):
    paths = []
    for i, evals in enumerate([["100 300 100 100", "200 200 0 0", "0 0 0 0"],
                               ["50 50 50 50", "0 0 10 10", "0 0 0 0"]]):
        p = tmp_path / f"b{i}.csv"
        p.write_text("global_step,return_mean,returns\n" + "".join(
            f"{(k + 1) * 10},{sum(map(float, g.split())) / 4},{g}\n" for k, g in enumerate(evals)))
        paths.append(f"A={p}")
    atari_results.main(atari_results.Args(seed_table=paths, best_at_games=2,
                                          out_dir=str(tmp_path / "res")))
    row = next(csv.DictReader(open(tmp_path / "res" / "seed_table.csv")))
    # run 0: blocks' bests 200 and 100 -> 150; run 1: 50 and 50 -> 50
    assert row["best_at_2_games_per_run"] == "150.0 50.0"
    assert (row["best_at_2_games_mean"], row["best_at_2_games_std_over_runs"]) == ("100.0", "50.0")
    atari_results.main(atari_results.Args(seed_table=paths, out_dir=str(tmp_path / "res0")))
    assert "best_at" not in (tmp_path / "res0" / "seed_table.csv").read_text()  # off by default


def test_results_collector_seed_table_reports_greedy_evaluations_where_logged(tmp_path):
    paths = []
    for i, (vals, g) in enumerate([((100, 200, 300), 270), ((0, 100, 200), 90)]):
        p = tmp_path / f"g{i}.csv"
        p.write_text("global_step,return_mean,greedy_return_mean\n"
                     + "".join(f"{(k + 1) * 10},{v},{g}\n" for k, v in enumerate(vals)))
        paths.append(f"A={p}")
    atari_results.main(atari_results.Args(seed_table=paths, out_dir=str(tmp_path / "res")))
    rows = list(csv.DictReader(open(tmp_path / "res" / "seed_table.csv")))
    assert (rows[0]["greedy_last_mean"], rows[0]["greedy_last_std_over_runs"]) == ("180.0", "90.0")
    assert rows[0]["greedy_last_per_run"] == "270 90"
    old = tmp_path / "old.csv"  # a log without greedy evaluations: no greedy columns at all
    old.write_text("global_step,return_mean\n10,1\n20,2\n30,3\n")
    atari_results.main(atari_results.Args(seed_table=[paths[0], f"B={old}"],
                                          out_dir=str(tmp_path / "res2")))
    assert "greedy_last_mean" not in (tmp_path / "res2" / "seed_table.csv").read_text()


def test_results_collector_training_returns(tmp_path):
    log = tmp_path / "progress.csv"
    log.write_text("global_step,cpu_s,episode_return,episode_length\n10,1,100,5\n150,2,300,5\n"
                   "250,3,50,5\n")
    atari_results.main(atari_results.Args(train_returns=[str(log)], train_window=200,
                                          out_dir=str(tmp_path / "res")))
    rows = (tmp_path / "res" / "train_returns.csv").read_text().splitlines()
    assert [r.split(",")[1:] for r in rows[1:]] == [["0-200", "2", "200.0", "300.0"],
                                                    ["200-400", "1", "50.0", "50.0"]]


@pytest.mark.parametrize("flag", ["train_returns", "disc_bce", "kl_table", "episode_table"])
def test_results_collector_refuses_a_missing_log(tmp_path, capsys, flag):
    with pytest.raises(SystemExit) as e:
        atari_results.main(atari_results.Args(**{flag: [str(tmp_path / "nope.csv")]},
                                              out_dir=str(tmp_path / "res")))
    assert (e.value.code == 2
            and capsys.readouterr().err == f"error: {tmp_path / 'nope.csv'} does not exist\n")
    assert not (tmp_path / "res").exists()
