"""Tests of meirl_mujoco.py and its engine variants/mujoco_variants.py: the paper's maths against
hand values, the ensemble, and tiny runs (through the engine, which has the flags of tiny sizes).

Tiny demonstrations come from a randomly initialised actor (no shipped expert needed); every run
uses InvertedPendulum-v4 with budgets of a few dozen steps.
"""

import csv
import dataclasses
import json
import math
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import meirl_mujoco as mm
import mujoco_demos as md
import mujoco_nets as nets
import variants.mujoco_variants as vm
from runfiles import Timer, UsageError, atomic_save

ROOT = Path(__file__).resolve().parents[1]
ENV = "InvertedPendulum-v4"


# ---- fixtures ----
def make_demo(folder: Path, env_id=ENV, num_trajs=2, mutate=None) -> Path:
    env = md.make_env(env_id, 0.5)
    torch.manual_seed(0)
    actor = md.Actor(env.observation_space.shape[0], env.action_space.shape[0],
                     env.action_space.low, env.action_space.high, hidden=8)
    md.save_actor(actor, folder / f"{env_id}_actor.pt", {})
    out = md.collect_demos(env_id, 0.5, num_trajs, 0, expert=folder / f"{env_id}_actor.pt",
                           out=folder / f"{env_id}_demo.npz", progress=False)
    if mutate is not None:
        with np.load(out) as f:
            data = {k: f[k] for k in f.files}
        mutate(data)
        out = folder / f"{env_id}_mutated.npz"
        np.savez(out, **data)
    return out


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    return make_demo(tmp_path_factory.mktemp("demo"))


def tiny_args(demo_file, run_dir, **kw):
    base = dict(env_id=ENV, demo_path=str(demo_file), num_expert_trajs=2, total_timesteps=40,
                starting_step=20, batch_size=16, model_batch_size=16, model_hidden=16,
                ensemble_size=3, num_elites=2, policy_hidden=16, critic_hidden=16, disc_hidden=16,
                rollout_batch_size=4, elite_every=10, eval_every=20, eval_episodes=1,
                log_every=10**6, checkpoint_every=20, run_dir=str(run_dir), model_action_ratio=0.5)
    base.update(kw)
    return vm.Args(**base)


def teaching_args(demo_file, run_dir, **kw):
    """A tiny run of meirl_mujoco.py with its own flags only (its networks at the paper's sizes)."""
    base = dict(env_id=ENV, demo_path=str(demo_file), num_expert_trajs=2, total_timesteps=40,
                starting_step=20, batch_size=16, ensemble_size=3, num_elites=2,
                rollout_batch_size=4, eval_every=20, eval_episodes=1, checkpoint_every=20,
                run_dir=str(run_dir), model_action_ratio=0.5)
    return mm.Args(**base | kw)


def read_eval(run_dir):
    with open(Path(run_dir) / "eval.csv", newline="") as f:
        return list(csv.DictReader(f))


# ---- the paper's formulas against hand-computed values ----
def test_shaping_term_and_logit_hand_values():
    R, phi_s, next_phi, gamma, log_pi = torch.tensor(1.0), torch.tensor(2.0), torch.tensor(
        3.0), 0.9, torch.tensor(-0.5)
    assert mm.shaping_term(phi_s, next_phi, gamma).item() == pytest.approx(0.9 * 3 - 2)
    f = mm.shaped_reward(R, phi_s, next_phi, gamma)
    assert f.item() == pytest.approx(1.0 + 2.7 - 2.0)
    logit = vm.discriminator_logit(f, log_pi)
    assert logit.item() == pytest.approx(1.7 + 0.5)
    # D = exp(f) / (exp(f) + pi) of eq. (equation::discriminator), directly
    D = math.exp(1.7) / (math.exp(1.7) + math.exp(-0.5))
    assert torch.sigmoid(logit).item() == pytest.approx(D)
    # the loss of eq. (disc_loss) from logits equals -log D - log(1 - D') computed by hand
    loss = vm.disc_loss(logit.view(1), torch.tensor([0.3]))
    assert loss.item() == pytest.approx(-math.log(D) - math.log(1 - 1 / (1 + math.exp(-0.3))),
                                        rel=1e-6)
    # planted failure: a wrong gamma gives a different value, so the check above can fail
    assert mm.shaped_reward(R, phi_s, next_phi, 0.5).item() != pytest.approx(f.item())


def test_disc_loss_stable_for_extreme_logits():
    loss = vm.disc_loss(torch.tensor([-200.0]), torch.tensor([200.0]))
    assert torch.isfinite(loss) and loss.item() == pytest.approx(400.0)


def test_zero_potential_reduces_to_R():
    R = torch.randn(5, 1)
    zero = torch.zeros(5, 1)
    assert torch.equal(mm.shaped_reward(R, zero, zero, 0.99), R)
    # planted: phi != 0 changes f
    assert not torch.allclose(mm.shaped_reward(R, zero + 1.0, zero, 0.99), R)


def test_terminal_next_state_has_zero_potential():
    phi_next = torch.full((2, 3, 1), 5.0)
    terminal = torch.tensor([[True, False, False], [True, True, False]])
    e = mm.expected_next_potential(phi_next, terminal)
    assert e.squeeze(-1).tolist() == pytest.approx([0.0, 2.5, 5.0])


def test_critic_target_terminal_vs_truncated():
    r, q_next = torch.tensor([[1.0], [1.0]]), torch.tensor([[10.0], [10.0]])
    terminated = torch.tensor([[False], [True]])  # row 0 may be a truncation: it still bootstraps
    v_abs = mm.absorbing_value(torch.tensor([-0.5]), 0.9)
    assert v_abs.item() == pytest.approx(-5.0)
    t = mm.critic_target(r, q_next, terminated, 0.9, v_abs)
    assert t.squeeze(-1).tolist() == pytest.approx([1 + 9.0, 1 - 4.5])
    t_mask = mm.critic_target(r, q_next, terminated, 0.9, torch.zeros(1))
    assert t_mask.squeeze(-1).tolist() == pytest.approx([10.0, 1.0])


def test_soft_next_value_sac_and_target_centred():
    # entropy estimates -3 and -1
    q, log_pi = torch.tensor([[10.0], [10.0]]), torch.tensor([[3.0], [1.0]])
    sac = vm.soft_next_value(q, log_pi, 0.5, 0.0)
    # below zero entropy the bonus is negative
    assert sac.squeeze(-1).tolist() == pytest.approx([8.5, 9.5])
    centred = vm.soft_next_value(q, log_pi, 0.5, -1.0)  # target entropy -|A| = -1
    # at the target (log pi = 1) the bonus is 0
    assert centred.squeeze(-1).tolist() == pytest.approx([9.0, 10.0])
    # a survived step is worth alpha |A| more than under SAC, whatever the action: the actor's loss
    # is unchanged
    assert (centred - sac).squeeze(-1).tolist() == pytest.approx([0.5, 0.5])


def test_policy_reward_equals_logit():
    f, log_pi = torch.randn(100, 1), torch.randn(100, 1)
    logit = vm.discriminator_logit(f, log_pi)
    D = torch.exp(f) / (torch.exp(f) + torch.exp(log_pi))
    log_d_ratio = torch.log(D) - torch.log(1 - D)
    assert torch.allclose(vm.policy_reward_from_logit(logit, f, "logit"), log_d_ratio, atol=1e-4)
    # planted failure: the alternative reward f is not the logit
    assert not torch.allclose(vm.policy_reward_from_logit(logit, f, "f"), log_d_ratio, atol=1e-4)


def test_soft_logit_is_the_logit_objective_at_one_more_temperature():
    # soft value of one state with 5 actions: reward f - log pi at temperature alpha == reward f at
    # alpha + 1
    rng = np.random.default_rng(0)
    pi = torch.as_tensor(rng.dirichlet(np.ones(5)))
    f = torch.as_tensor(rng.normal(size=5))
    alpha = 0.3
    logit_form = (
        pi * (vm.policy_reward_from_logit(f - pi.log(), f, "logit") - alpha * pi.log())).sum()
    for kind, equal in (("soft-logit", True), ("f", False)):
        t = alpha + vm.extra_temperature(kind)
        other = (pi * (vm.policy_reward_from_logit(f - pi.log(), f, kind) - t * pi.log())).sum()
        assert torch.isclose(logit_form, other).item() == equal, kind
    assert vm.extra_temperature("logit") == 0.0


def test_negative_samples_come_from_the_current_policy():
    torch.manual_seed(0)
    actor = nets.Actor(3, 2, -2 * np.ones(2, np.float32), 2 * np.ones(2, np.float32), 16)
    obs = torch.randn(4000, 3)
    mean, log_std = actor(obs)
    stored = torch.full((4000, 2), 1.9)  # an old policy's actions, far from this one's mode
    with torch.no_grad():
        a, lp = vm.negative_samples(actor, mean, log_std, stored, "policy-actions")
        assert not torch.equal(a, stored)
        torch.testing.assert_close(lp, actor.log_prob(mean, log_std, a), atol=2e-3, rtol=1e-4)
        a_r, lp_r = vm.negative_samples(actor, mean, log_std, stored, "replay")
        assert torch.equal(a_r, stored)
        # the point of resampling: stale actions are far less likely under pi than pi's own
        assert lp_r.mean() < lp.mean() - 1.0


@pytest.mark.parametrize("negatives", ["policy-actions", "replay"])
def test_disc_synthetic_puts_the_d_gen_rows_on_the_policy_side(negatives):
    """The discriminator's policy side: D_env rows only, or with --disc-synthetic exactly SAC's rows
    (the first n_real D_env rows and the D_gen rows), so R and phi train where SAC takes its
    reward."""
    torch.manual_seed(0)
    B, n_gen, obs_dim, act_dim = 4, 2, 3, 1
    actor = nets.Actor(obs_dim, act_dim, -np.ones(1, np.float32), np.ones(1, np.float32), 8)
    # expert rows hold 0, D_env rows 1, D_gen rows 2 in every coordinate
    obs = torch.cat(
        [torch.zeros(B, obs_dim), torch.ones(B, obs_dim), 2 * torch.ones(n_gen, obs_dim)])
    act = torch.zeros(len(obs), act_dim)
    sac_rows = torch.cat([torch.arange(B, 2 * B - n_gen), torch.arange(2 * B, 2 * B + n_gen)])
    term = torch.zeros(len(obs), 1, dtype=torch.bool)
    sides = {}
    for flag in (False, True):
        args = vm.Args(env_id=ENV, reward_shaping="none", disc_synthetic=flag,
                       disc_negatives=negatives)
        o, _, _, _, _, _, rows = vm.discriminator_inputs(None, actor, None, None, obs, act,
                                                         obs.clone(), term, sac_rows, B, args,
                                                         negatives == "policy-actions")
        assert len(rows) == 2 * B and (o[rows[:B]] == 0).all()
        sides[flag] = o[rows[B:], 0].tolist()
    assert sides[False] == [1.0] * B
    assert sides[True] == [1.0] * (B - n_gen) + [2.0] * n_gen


def test_normaliser_keeps_a_constant_coordinate_at_unit_scale():
    """A coordinate that never varies (InvertedDoublePendulum's constraint forces) is centred, not
    divided by a
    floor: an error of 0.01 there stays 0.01, where a 1e-3 floor made it 10 standard units."""
    data = torch.stack([torch.tensor([0.0, 2.0, 4.0, 6.0]), torch.zeros(4)], -1)
    norm = nets.Normaliser(2)
    norm.set(data)
    torch.testing.assert_close(norm.std, torch.tensor([float(data[:, 0].std()), 1.0]))
    torch.testing.assert_close(norm(torch.tensor([[3.0, 0.01]])), torch.tensor([[0.0, 0.01]]))


def test_expert_log_probs_finite_at_action_bounds():
    low, high = -np.ones(2, np.float32) * 3, np.ones(2, np.float32) * 3
    actor = nets.Actor(4, 2, low, high, 8)
    mean, log_std = actor(torch.randn(3, 4))
    bounds = torch.tensor([[3.0, -3.0], [-3.0, 3.0], [0.0, 3.0]])
    lp = actor.log_prob(mean, log_std, bounds)
    assert torch.isfinite(lp).all()
    # planted failure: without clipping before atanh the same actions give an infinite log-prob
    x = torch.atanh((bounds - actor.action_bias) / actor.action_scale)
    assert not torch.isfinite(
        nets.squashed_gaussian_log_prob(x, mean, log_std, actor.action_scale)).all()


def test_squashed_log_prob_matches_change_of_variables():
    torch.manual_seed(0)
    actor = nets.Actor(3, 1, np.array([-2.0], np.float32), np.array([2.0], np.float32), 8)
    mean, log_std = actor(torch.randn(4, 3))
    a, lp = actor.sample(mean, log_std)
    # log pi(a) = log N(x) - log |da/dx|, da/dx = scale (1 - tanh(x)^2)
    x = torch.atanh(a / 2.0)
    ref = torch.distributions.Normal(mean, log_std.exp()).log_prob(x) - torch.log(
        2.0 * (1 - torch.tanh(x) ** 2))
    assert torch.allclose(lp, ref, atol=1e-3)
    assert torch.allclose(actor.log_prob(mean, log_std, a), lp, atol=1e-3)


# ---- the ensemble ----
def linear_gaussian_data(n, sigma, seed=0):
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(n, 2, generator=g)
    a = torch.rand(n, 1, generator=g) * 2 - 1
    A = torch.tensor([[0.1, -0.2], [0.3, 0.05]])
    b = torch.tensor([[0.5, -0.4]])
    s2 = s + s @ A.T + a * b + sigma * torch.randn(n, 2, generator=g)
    return s, a, s2


def fit_ensemble(sigma, steps=400):
    torch.manual_seed(0)
    s, a, s2 = linear_gaussian_data(2000, sigma)
    model = nets.GaussianEnsemble(3, 2, 1, 32, 2)
    model.input_norm.set(torch.cat([s, a], -1))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    losses = []
    g = torch.Generator().manual_seed(1)
    for _ in range(steps):
        idx = torch.randint(0, 2000, (3, 64), generator=g)
        loss = model.loss(s[idx], a[idx], s2[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    s_t, a_t, _ = linear_gaussian_data(500, sigma, seed=2)
    _, log_var = model(s_t.expand(3, -1, -1), a_t.expand(3, -1, -1))
    return model, losses, (0.5 * log_var).exp().mean().item()


def test_ensemble_nll_falls_and_recovers_noise_scale():
    _, losses, std = fit_ensemble(0.3)
    assert np.mean(losses[-50:]) < np.mean(losses[:50]) - 1.0
    assert std == pytest.approx(0.3, rel=0.25)
    # planted failure: data with another noise scale gives a clearly different estimate
    _, _, std_small = fit_ensemble(0.05)
    assert std_small != pytest.approx(0.3, rel=0.25)


def test_elites_are_lowest_heldout_error_and_sampling_uses_only_elites():
    model, _, _ = fit_ensemble(0.3, steps=200)
    with torch.no_grad():
        model.weights[-1][1].add_(5.0)  # ruin member 1
    s, a, s2 = linear_gaussian_data(300, 0.3, seed=3)
    err = model.heldout_mse(s[None], a[None], s2[None])
    elites = nets.select_elites(err, 2)
    assert sorted(elites.tolist()) == [0, 2]
    assert nets.select_elites(torch.tensor([3.0, 1.0, 2.0, 0.5]), 2).tolist() == [3, 1]
    model.elites.copy_(elites)
    samples = model.sample_next(s, a, num_samples=3)
    assert samples.shape == (3, 300, 2)
    # member 1 would be off by about 5 in every row
    assert ((samples - s2).abs().mean() < 2.0).item()
    model.elites.copy_(torch.tensor([1, 1]))  # planted failure: the ruined member is visibly off
    assert ((model.sample_next(s, a, 1) - s2).abs().mean() > 2.0).item()


def test_mean_rollouts_are_the_elite_mean_without_noise():
    model, _, _ = fit_ensemble(0.3, steps=200)
    s, a, _ = linear_gaussian_data(300, 0.3, seed=3)
    model.elites.copy_(torch.tensor([0, 0]))  # one member: its mean is the only possible answer
    with torch.no_grad():
        mean, _ = model(s.expand(1, -1, -1), a.expand(1, -1, -1), torch.tensor([0]))
        det = model.sample_next(s, a, noise=False)[0]
        noisy = model.sample_next(s, a)[0]
    assert torch.allclose(det, s + mean[0], atol=1e-5)
    # planted failure: the sampled version differs by about the learned noise scale (0.3)
    assert (noisy - det).std().item() == pytest.approx(0.3, rel=0.3)


def test_elites_are_picked_at_forward_time_after_optimiser_steps():
    """No cached copy of the elites' weights: a prediction after an optimiser step or an elite
    change uses the current weights of the current elites."""
    torch.manual_seed(0)
    model = nets.GaussianEnsemble(3, 2, 1, 8, 2)
    opt = torch.optim.Adam(model.parameters(), lr=0.5, fused=True)
    s, a, s2 = linear_gaussian_data(64, 0.3)
    x = (s[None].expand(2, -1, -1), a[None].expand(2, -1, -1))
    before = model(*x, model.elites)[0]
    model.loss(s.expand(3, -1, -1), a.expand(3, -1, -1), s2.expand(3, -1, -1)).backward()
    opt.step()
    after = model(*x, model.elites)[0]
    # a stale copy of the weights would give the old prediction
    assert not torch.equal(before, after)
    every = model(s[None].expand(3, -1, -1), a[None].expand(3, -1, -1))[0]
    assert torch.equal(after, every[:2])
    model.elites.copy_(torch.tensor([2, 0]))
    assert torch.equal(model(*x, model.elites)[0], every[torch.tensor([2, 0])])


def test_terminal_fn_matches_env():
    for env_id in ("InvertedDoublePendulum-v4", "Hopper-v4", "InvertedPendulum-v4"):
        env = md.make_env(env_id, 0.5)
        fn = md.terminal_fn(env_id)
        rng = np.random.default_rng(0)
        o, _ = env.reset(seed=0)
        seen = 0
        for i in range(400):
            o, _, term, trunc, _ = env.step(
                rng.uniform(env.action_space.low, env.action_space.high))
            assert bool(fn(torch.as_tensor(o, dtype=torch.float32))) == term, env_id
            seen += term
            if term or trunc:
                o, _ = env.reset(seed=i + 1)
        assert seen > 0


# ---- tiny runs ----
COMBOS = [dict(reward_shaping=sh, model_rollouts=ro, policy_reward=pr)
          for sh in ("transition-aware", "none", "state-only", "sampled-next-state")
          for ro in (True, False) for pr in ("logit", "f")]
COMBOS += [dict(plain_sac=True), dict(terminal_handling="mask"),
           dict(grad_penalty=10.0, num_next_state_samples=3, noise_std=0.0),
           dict(reward_shaping="none", model_rollouts=False, model_action_ratio=0.0,
                model_train_every=3), dict(disc_negatives="replay"),
           dict(disc_negatives="replay", reward_shaping="none", grad_penalty=1.0),
           dict(policy_reward="soft-logit", disc_form="airl"), dict(rollout_sampling="mean"),
           dict(policy_reward="soft-logit", disc_form="airl", reward_shaping="none",
                model_rollouts=False), dict(method="dac", model_action_ratio=0.0),
           dict(method="meirl-paper"), dict(disc_form="airl", terminal_handling="mask"),
           dict(disc_synthetic=True), dict(disc_synthetic=True, disc_negatives="replay")]


@pytest.mark.parametrize("flags", COMBOS, ids=lambda d: "-".join(f"{k}={v}" for k, v in d.items()))
def test_smoke_every_flag_combination(demo, tmp_path, flags):
    if flags.get("noise_std") == 0.0:
        demo = make_demo(tmp_path, num_trajs=2, mutate=lambda d: d.update(meta=np.array(
            str(d["meta"]).replace('"noise_std": 0.5', '"noise_std": 0.0'))))
    out = vm.main(tiny_args(demo, tmp_path / "run", **flags))
    rows = read_eval(tmp_path / "run")
    assert [int(r["step"]) for r in rows] == [20, 40]
    assert all(math.isfinite(float(r["return_mean"])) for r in rows)
    if not flags.get("plain_sac"):
        assert math.isfinite(float(rows[-1]["disc_loss"]))
    ck = torch.load(tmp_path / "run" / "checkpoint.pt", weights_only=False)
    assert ck["step"] == 40 and out["steps"] == 40


def test_same_seed_same_run(demo, tmp_path):
    for name in ("a", "b"):
        mm.main(teaching_args(demo, tmp_path / name, total_timesteps=60))
    keys = ("return_mean", "disc_loss", "model_error", "expert_D")
    a, b = read_eval(tmp_path / "a"), read_eval(tmp_path / "b")
    assert [[r[k] for k in keys] for r in a] == [[r[k] for k in keys] for r in b]
    mm.main(teaching_args(demo, tmp_path / "c", total_timesteps=60, seed=1))
    # planted
    assert [r["disc_loss"] for r in read_eval(tmp_path / "c")] != [r["disc_loss"] for r in a]


def test_run_info_names_the_demonstrations_return_and_the_cpu(demo, tmp_path):
    mm.main(teaching_args(demo, tmp_path / "run"))
    info = json.loads((tmp_path / "run" / "run_info.json").read_text())
    with np.load(demo) as f:
        assert info["demo_return_mean"] == pytest.approx(float(np.mean(f["episode_returns"][:2])))
    assert info["cpu_capability"] == torch.backends.cpu.get_cpu_capability()


def test_same_seed_same_networks_whether_or_not_demos_were_cached(tmp_path, monkeypatch):
    # collects from the shipped expert on first use
    monkeypatch.setattr(md, "DEMO_DIR", tmp_path / "demos")
    runs = []
    for name in ("miss", "hit"):
        args = tiny_args(None, tmp_path / name, demo_path=None, num_expert_trajs=1,
                         total_timesteps=30)
        vm.main(args)
        runs.append(torch.load(tmp_path / name / "checkpoint.pt", weights_only=False)["actor"])
    assert len(list((tmp_path / "demos").glob("*.npz"))) == 1
    for k in runs[0]:
        torch.testing.assert_close(runs[0][k], runs[1][k], rtol=0, atol=0)


def test_final_policy_is_evaluated_once_on_fresh_episodes(demo, tmp_path):
    """final.json: the final policy on --final-eval-episodes episodes whose seeds no periodic
    evaluation uses; a resumed finished run keeps it, a longer budget evaluates its own final
    policy."""
    run = tmp_path / "run"
    out = vm.main(tiny_args(demo, run, total_timesteps=40, final_eval_episodes=7))
    final = json.loads((run / "final.json").read_text())
    assert final["episodes"] == 7 and len(final["returns"]) == 7 and final["step"] == 40
    assert final["seeds_from"] >= mm.EVAL_SEED_BASE + 10**6  # far from the periodic seeds
    assert out["final_return"] == pytest.approx(np.mean(final["returns"]))
    env = md.make_env(ENV, 0.5)
    actor = nets.Actor(env.observation_space.shape[0], env.action_space.shape[0],
                       env.action_space.low,
                     env.action_space.high, 16)
    actor.load_state_dict(torch.load(run / "checkpoint.pt", weights_only=False)["actor"])
    played = md.policy_episodes(env, actor.act, 7, mm.FINAL_EVAL_SEED_BASE)
    again = [e["return"] for e in played]
    assert final["returns"] == pytest.approx(again)  # the checkpoint's policy on those seeds
    text = (run / "final.json").read_text()
    vm.main(tiny_args(demo, run, total_timesteps=40, final_eval_episodes=7, resume=True))
    assert (run / "final.json").read_text() == text
    vm.main(tiny_args(demo, run, total_timesteps=60, final_eval_episodes=7, resume=True))
    assert json.loads((run / "final.json").read_text())["step"] == 60


def test_resume_continues_where_it_stopped(demo, tmp_path):
    run = tmp_path / "run"
    vm.main(tiny_args(demo, run, total_timesteps=40))
    ck = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck["step"] == 40
    before = (run / "args.json").read_text()
    with pytest.raises(ValueError, match="already holds a run"):
        vm.main(tiny_args(demo, run, total_timesteps=80))
    # nothing overwritten
    assert torch.load(run / "checkpoint.pt", weights_only=False)["step"] == 40
    out = vm.main(tiny_args(demo, run, total_timesteps=80, resume=True))
    assert out["steps"] == 40  # only the 40 new steps ran
    assert [int(r["step"]) for r in read_eval(run)] == [20, 40, 60, 80]
    ck2 = torch.load(run / "checkpoint.pt", weights_only=False)
    assert ck2["step"] == 80 and ck2["rb"]["size"] == 80
    assert (run / "args.json").read_text() == before
    with pytest.raises(ValueError, match="different --reward-shaping"):
        vm.main(tiny_args(demo, run, total_timesteps=100, resume=True, reward_shaping="none"))


def test_resume_of_a_record_without_a_newer_flag_compares_with_what_it_did(demo, tmp_path):
    """A run recorded before --entropy-bonus existed ran SAC's bonus: resuming it with another value
    is refused."""
    run = tmp_path / "run"
    vm.main(tiny_args(demo, run, total_timesteps=40))
    path = run / "checkpoint.pt"
    ck = torch.load(path, weights_only=False)
    del ck["args"]["entropy_bonus"]
    atomic_save(ck, path)
    with pytest.raises(ValueError, match="different --entropy-bonus"):
        vm.main(
            tiny_args(demo, run, total_timesteps=60, resume=True, entropy_bonus="target-centred"))
    assert vm.main(tiny_args(demo, run, total_timesteps=60, resume=True,
                             entropy_bonus="sac"))["steps"] == 20


# ---- bad input ----
def bad_args_cases(demo, tmp_path):
    other = make_demo(tmp_path, env_id="InvertedDoublePendulum-v4", num_trajs=1)
    nan = make_demo(tmp_path, mutate=lambda d: d["observations"].__setitem__((0, 0), np.nan))
    return [
        (dict(env_id="Pendulum-v9"), "unknown env id"),
        (dict(demo_path=str(other)), "holds demonstrations for InvertedDoublePendulum-v4"),
        (dict(env_id="InvertedDoublePendulum-v4", demo_path=str(demo)), "holds demonstrations for"),
        (dict(demo_path=str(nan)), "NaN or inf"),
        (dict(num_elites=5, ensemble_size=3), r"--num-elites must be .*in \[1, 3\]"),
        (dict(noise_std=-0.1), "noise-std"),
        (dict(horizon=0), "horizon"),
        (dict(num_expert_trajs=5), "hold 2 trajectories"),
        (dict(demo_path=str(tmp_path / "missing.npz")), "not found"),
        (dict(starting_step=40), "starting-step"),
        (dict(buffer_size=10**10, total_timesteps=10**11), "GiB"),
        (dict(method="dac", grad_penalty=1.0), "--method dac sets"),
        (dict(policy_reward="soft-logit"), "needs --disc-form airl"),
        (dict(threads=-1), "threads"),
        *([(dict(device="cuda"), "no CUDA device")] if not torch.cuda.is_available() else []),
        (dict(seed=-1), "--seed must be in"),
        (dict(demo_seed=2**31), "--demo-seed must be in"),
    ]


def test_unusable_run_dir_is_refused_before_anything_runs(demo, tmp_path):
    a_file = tmp_path / "file"
    a_file.write_text("not a folder")
    for run_dir, msg in ((a_file, "is a file"), (a_file / "run", "lies under")):
        with pytest.raises(ValueError, match=msg):
            vm.main(tiny_args(demo, run_dir))
    assert a_file.read_text() == "not a folder"


def test_bad_input_one_clear_error_and_nothing_written(demo, tmp_path):
    for i, (kw, msg) in enumerate(bad_args_cases(demo, tmp_path)):
        run = tmp_path / f"bad{i}"
        with pytest.raises(ValueError, match=msg) as e:
            vm.main(tiny_args(demo, run, **kw))
        assert "\n" not in str(e.value)
        assert not run.exists(), kw


def test_obs_shape_mismatch_is_rejected(demo, tmp_path):
    bad = make_demo(tmp_path, mutate=lambda d: d.update(
        observations=np.zeros((len(d["observations"]), 3), np.float32),
                                                       next_observations=np.zeros((
                                                           len(d["observations"]), 3), np.float32)))
    with pytest.raises(ValueError, match="observation dim 3"):
        vm.main(tiny_args(demo, tmp_path / "run", demo_path=str(bad)))


@pytest.mark.parametrize("script", ["meirl_mujoco.py", "variants/mujoco_variants.py"])
def test_cli_bad_input_exits_nonzero_with_one_line(tmp_path, script):
    with warnings.catch_warnings():
        r = subprocess.run([sys.executable, str(ROOT / script), "--env-id", "Nope-v0",
                            "--run-dir", str(tmp_path / "r")], capture_output=True, text=True,
                           cwd=ROOT)
    assert r.returncode == 2
    assert r.stderr.strip().startswith("error: unknown env id") and len(
        r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("path, module", [("meirl_mujoco.py", mm),
                                          ("variants/mujoco_variants.py", vm)])
def test_every_arg_has_a_help_comment(path, module):
    """Each field of Args has its help (tyro reads it) inline or in the comment line above it."""
    import ast

    text = (ROOT / path).read_text()
    lines = text.splitlines()
    tree = ast.parse(text)
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Args")
    fields = [s for s in cls.body if isinstance(s, ast.AnnAssign)]

    def helped(s):
        above = lines[s.lineno - 2].strip()
        return "  # " in lines[s.lineno - 1] or (above.startswith("#") and "----" not in above)

    assert [s.target.id for s in fields if not helped(s)] == []
    parent = len(dataclasses.fields(mm.Args)) if module is vm else 0
    assert len(fields) + parent == len(dataclasses.fields(module.Args))


def test_buffer_state_survives_wrap_and_larger_capacity():
    rb = nets.ReplayBuffer(5, 1, 1)
    for i in range(7):  # wraps: holds items 2..6
        rb.add_batch(np.array([[i]]), np.array([[0.0]]), np.array([[i + 1]]), [0.0], [False])
    big = nets.ReplayBuffer(10, 1, 1)
    big.load(rb.state())
    assert big.obs[:5, 0].tolist() == [2, 3, 4, 5, 6]
    newest = big.get(big.recent_indices(2, 50, np.random.default_rng(0)))[0]
    assert set(newest[:, 0].tolist()) == {5.0, 6.0}
    with pytest.raises(ValueError, match="more than the capacity"):
        nets.ReplayBuffer(3, 1, 1).load(rb.state())


# ---- discriminator forms, the GAIL reward and the --method presets ----
def test_gail_form_and_reward_hand_values():
    f, log_pi = torch.tensor([0.3, -2.0]), torch.tensor([-1.0, -5.0])
    # D = sigmoid(f): no policy term
    assert torch.equal(vm.discriminator_logit(f, log_pi, "gail"), f)
    assert torch.allclose(vm.discriminator_logit(f, log_pi, "airl"), f - log_pi)
    D = torch.sigmoid(f)
    r = vm.policy_reward_from_logit(f, f, "gail")
    assert torch.allclose(r, -torch.log(1 - D), atol=1e-6)  # GAIL's -log(1 - D)
    assert (r > 0).all()  # positive everywhere: surviving one more step always pays
    assert torch.allclose(vm.absorbing_reward(torch.tensor([-21.0]), "gail"), torch.tensor([0.0]),
                          atol=1e-8)
    # planted: unbounded below
    assert vm.absorbing_reward(torch.tensor([-21.0]), "logit").item() == -21.0


def test_method_presets_set_their_fields_and_refuse_clashes(tmp_path):
    dac = vm.resolve_defaults(vm.Args(env_id=ENV, method="dac", run_dir=str(tmp_path / "r")))
    assert (dac.disc_form, dac.reward_shaping, dac.model_rollouts, dac.grad_penalty,
            dac.disc_negatives, dac.policy_reward,
            dac.model_action_ratio) == ("gail", "none", False, 10.0, "replay", "logit", 0.0)
    paper = vm.resolve_defaults(
        vm.Args(env_id=ENV, method="meirl-paper", run_dir=str(tmp_path / "r")))
    assert (paper.disc_form, paper.policy_reward, paper.grad_penalty) == ("airl", "logit", 0.0)
    with pytest.raises(UsageError, match="--method dac sets --grad-penalty 10.0"):
        vm.resolve_defaults(vm.Args(env_id=ENV, method="dac", grad_penalty=1.0))
    with pytest.raises(UsageError, match="soft-logit"):
        vm.validate(vm.resolve_defaults(vm.Args(env_id=ENV, policy_reward="soft-logit")))


def test_synthetic_share_cap_is_per_task_and_a_given_value_stays(tmp_path):
    share = {env: mm.resolve_defaults(
        mm.Args(env_id=env, run_dir=str(tmp_path / "r"))).max_synthetic_ratio
             for env in ("InvertedPendulum-v4", "InvertedDoublePendulum-v4", "Hopper-v4")}
    assert share == {"InvertedPendulum-v4": 0.25, "InvertedDoublePendulum-v4": 0.5,
                     "Hopper-v4": 0.5}
    given = mm.resolve_defaults(
        mm.Args(env_id="InvertedPendulum-v4", max_synthetic_ratio=0.5, run_dir=str(tmp_path)))
    assert given.max_synthetic_ratio == 0.5
    with pytest.raises(UsageError, match="--max-synthetic-ratio must be .*in"):
        mm.validate(mm.resolve_defaults(mm.Args(env_id="Hopper-v4", max_synthetic_ratio=1.5)))


def progress(module, args, step, last, best, model_error, sps, learn_sps=None):
    """module.progress_line with a state and a timer that have measured sps (learn_sps)."""
    timer = Timer(0)
    timer.total = step / sps
    if learn_sps is not None:
        timer.train_steps, timer.train = 1000, 1000 / learn_sps
    state = mm.RunState(step, None, best, model_error, dict(last))
    return module.progress_line(args, step, state, timer)


def test_progress_line_names_the_phase_before_learning(tmp_path):
    last = {"return": float("nan"), "disc_loss": float("nan")}
    meirl = mm.resolve_defaults(mm.Args(env_id=ENV, run_dir=str(tmp_path / "r")))
    dac = vm.resolve_defaults(vm.Args(env_id=ENV, method="dac", run_dir=str(tmp_path / "r")))
    assert vm.uses_model(vm.resolve_defaults(vm.Args(env_id=ENV))) and not vm.uses_model(dac)
    early = meirl.starting_step // 2
    assert "pre-training the model" in progress(mm, meirl, early, last, -math.inf, 0.5, 100.0)
    line = progress(vm, dac, early, last, -math.inf, float("nan"), 100.0)
    assert "random actions before learning" in line and "model" not in line and "nan" not in line
    line = progress(vm, dac, dac.starting_step + 1, last, -math.inf, math.nan, 100.0)
    assert "no evaluation yet" in line
    line = progress(vm, dac, dac.starting_step + 1, {"return": 1.0, "disc_loss": 0.5}, 1.0,
                    math.nan, 100.0)
    assert "return 1.0 (best 1.0) disc_loss 0.500" in line and "nan" not in line


def test_progress_eta_counts_at_the_learning_rate(tmp_path):
    last = {"return": 1.0, "disc_loss": 0.5}
    args = mm.resolve_defaults(mm.Args(env_id=ENV, total_timesteps=70_000, starting_step=9_000,
                                       run_dir=str(tmp_path / "r")))
    line = progress(mm, args, 4000, last, -math.inf, 0.5, 100.0)
    # 5000 steps at 100/s
    assert line.endswith("SPS 100, learning starts in 0:01") and "ETA" not in line
    # 60k steps left: at the pre-training average of 100/s it would say 10 min; at the learning
    # rate, 50 min
    line = progress(mm, args, 10_000, last, 1.0, 0.5, 100.0, learn_sps=20.0)
    assert line.endswith("SPS 20 ETA 0:50")
    assert progress(mm, args, 10_000, last, 1.0, 0.5, 100.0).endswith("SPS 100 ETA 0:10")


def test_training_episode_seeds_are_disjoint_from_demos_and_evaluation():
    seeds = {mm.training_episode_seed(s, e) for s in (0, 5, 10) for e in range(2000)}
    assert len(seeds) == 6000  # no two runs of the paper's seeds share an episode
    assert not seeds & set(range(100_000))  # demonstrations use seeds 0, 1, ...
    assert not seeds & set(range(mm.EVAL_SEED_BASE, mm.EVAL_SEED_BASE + 1000))


def test_no_autotune_keeps_alpha_fixed(demo, tmp_path):
    vm.main(tiny_args(demo, tmp_path / "fixed", autotune=False, alpha=0.2))
    ck = torch.load(tmp_path / "fixed" / "checkpoint.pt", weights_only=False)
    assert ck["log_alpha"].item() == pytest.approx(math.log(0.2), abs=1e-7)
    vm.main(tiny_args(demo, tmp_path / "tuned", alpha=0.2))
    tuned = torch.load(tmp_path / "tuned" / "checkpoint.pt", weights_only=False)["log_alpha"].item()
    assert abs(tuned - math.log(0.2)) > 1e-6  # starts at --alpha, then tuned
