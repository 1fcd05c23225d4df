"""Can the RSSM features of a meirl_atari.py run separate expert from agent transitions at all?

    python studies/atari/latent_discriminator/probe_latent_disc.py \\
        --run-dir runs/meirl_atari/SI_meirl_small_100k_seed2 \\
        --extra-wm-updates 0 1000 3000 6000 \\
        --out studies/atari/latent_discriminator/probe_expert256_seed2.csv

ME-IRL's online discriminator (R_theta, phi_theta on RSSM features (h, z)) stays close to chance on
SpaceInvaders at the small preset while CNN-AIRL's (on frames) separates the two. This probe loads
a run's checkpoint (world model, replay buffer) and its demonstrations, freezes features, and
trains fresh MLP classifiers offline (the discriminator's width and depth, Adam at --lr, the same
cross-entropy), reporting the held-out cross-entropy (chance: 2 ln 2 = 1.386). By default the
held-out part is whole demonstrations (the last 20%) and every fifth 5000-row block of the replay,
so memorising the 10 demonstrations does not count as separation (--split transitions: random
transitions instead). Inputs: the full feature (h, z), feature + one-hot action, z alone, the
action alone, and, as the pixel reference, a CNN-AIRL-sized CNN on 4 stacked frames (state only). It
then continues training the run's world model on the same replay + demos for --extra-wm-updates
gradient steps (the run's batch and learning rate) and probes again. Lower held-out BCE with more
world-model training means the features, not the discriminator, limit separation.

The checkpoint is only read (checkpoints are not committed: a small-preset 100k run's is about
420 MB, so rerun the run's training command first). Numbers are seeded (--seed) and reproducible on
one machine. A run that used the shipped demonstrations is probed against whatever is shipped now:
for runs made against an earlier expert, pass that expert's demonstrations with --demo-dir. The
demonstrations must come through the run's observation pipeline (atari_env.OBS_PIPELINE).
"""

from __future__ import annotations

import csv
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))
import atari_nets as an  # noqa: E402
from runfiles import run_cli  # noqa: E402
from studies.atari.common import av, ma, refuse_existing, seeded  # noqa: E402

CHANCE = 2 * float(np.log(2))


@dataclasses.dataclass
class Args:
    run_dir: str
    """a meirl_atari.py run directory of method meirl (reads checkpoint.pt only)"""
    demo_dir: str | None = None
    """demonstrations to probe (default: the run's --demo-dir, else experts/atari/<game>-v5)"""
    out: str = "runs/probe_latent_disc.csv"
    """CSV to write (refused if it exists, unless --force)"""
    extra_wm_updates: tuple[int, ...] = (0, 1000, 3000)
    """probe after this many more world-model gradient steps (ascending; 0 = the run's own model)"""
    probe_batches: int = 30
    """16-sequence batches of each side per probe (features of their in-episode transitions)"""
    classifier_steps: int = 3000
    """Adam steps of each fresh classifier (64 expert + 64 agent transitions per step)"""
    lr: float = 3e-4
    """classifier learning rate (meirl_atari's --disc-lr default)"""
    split: str = "trajectories"
    """held-out split: trajectories (whole demonstrations and replay blocks) or transitions"""
    frames_classifier: bool = True
    """also train a CNN-AIRL-sized CNN on 4 stacked frames (state only) at the first probe point"""
    seed: int = 0
    """seed of torch and numpy"""
    force: bool = False
    """overwrite --out"""


def slice_buffer(buf, ranges):
    """A new SequenceBuffer of the logical row ranges [lo, hi) of buf, each range starting an
    episode."""
    n = sum(hi - lo for lo, hi in ranges)
    out = ma.SequenceBuffer(max(n, 1))
    for lo, hi in ranges:
        rows = buf.order(np.arange(lo, hi))
        for k, r in enumerate(rows):
            out.add(buf.obs[r], buf.prev_action[r], bool(buf.is_first[r]) or k == 0,
                    bool(buf.is_terminal[r]))
    return out


def split_buffers(agent, expert, block=5000):
    """(agent_train, agent_test, expert_train, expert_test) split by whole demonstrations / replay
    blocks."""
    starts = list(np.flatnonzero(expert.is_first[: expert.size])) + [expert.size]
    n_traj = len(starts) - 1
    n_train = max(1, min(n_traj - 1, round(0.8 * n_traj)))
    if n_traj < 2:
        raise ma.UsageError("the trajectory split needs at least 2 demonstrations")
    e_train = slice_buffer(expert, [(starts[0], starts[n_train])])
    e_test = slice_buffer(expert, [(starts[n_train], starts[-1])])
    blocks = [(lo, min(lo + block, agent.size)) for lo in range(0, agent.size, block)]
    test = [b for i, b in enumerate(blocks) if i % 5 == 4] or blocks[-1:]
    train = [b for b in blocks if b not in test] or blocks[:1]
    return slice_buffer(agent, train), slice_buffer(agent, test), e_train, e_test


def frame_transitions(buf, n, k, rng):
    rows = av.sample_transitions(buf, n, rng)
    return torch.as_tensor(av.stacked(buf, rows, k))


def held_out_bce_frames(train_a, test_a, train_e, test_e, a, steps, lr, seed):
    """CNN-AIRL-sized state classifier (Encoder on --frame-stack frames + MLP), trained and tested
    like held_out_bce (2000 transitions per side for each BCE)."""
    torch.manual_seed(seed)
    enc = an.Encoder(a.cnn_multiplier, a.frame_stack)
    net = torch.nn.Sequential(enc, ma.mlp(enc.out_dim, 1, a.dense_units, a.mlp_layers))
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        xe = frame_transitions(train_e, 64, a.frame_stack, rng)
        xp = frame_transitions(train_a, 64, a.frame_stack, rng)
        loss = ma.discriminator_loss(net(xe).squeeze(-1), net(xp).squeeze(-1))
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        bce = []
        for e_buf, a_buf in ((test_e, test_a), (train_e, train_a)):
            xe = frame_transitions(e_buf, 2000, a.frame_stack, rng)
            xp = frame_transitions(a_buf, 2000, a.frame_stack, rng)
            bce.append(ma.discriminator_loss(net(xe).squeeze(-1), net(xp).squeeze(-1)).item())
        return tuple(bce)


def tensors(batch: dict) -> dict:
    return {k: torch.as_tensor(v) for k, v in batch.items()}


def features(wm, buf, a, n_actions, batches, rng):
    out = []
    for _ in range(batches):
        batch = tensors(buf.sample_sequences(16, a.sequence_length, rng))
        with torch.no_grad():
            h, z, _, _ = ma.filter_sequences(wm, batch, n_actions)
        out.append(ma.latent_transitions(h, z, batch))
    return {k: torch.cat([o[k] for o in out]) for k in out[0]}


def held_out_bce(x_agent, x_expert, width, layers, steps, lr, seed, n_p=None, n_e=None):
    """Fresh MLP classifier, expert = 1, trained on the first n_p / n_e rows of each side (default
    80%). Returns (BCE on the rest, BCE on the training rows)."""
    torch.manual_seed(seed)
    n_p = len(x_agent) * 4 // 5 if n_p is None else n_p
    n_e = len(x_expert) * 4 // 5 if n_e is None else n_e
    net = ma.mlp(x_agent.shape[1], 1, width, layers)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    for _ in range(steps):
        i, j = torch.randint(0, n_p, (64,)), torch.randint(0, n_e, (64,))
        loss = ma.discriminator_loss(net(x_expert[j]).squeeze(-1), net(x_agent[i]).squeeze(-1))
        opt.zero_grad()
        loss.backward()
        opt.step()

    def bce(x_e, x_p) -> float:
        with torch.no_grad():
            return ma.discriminator_loss(net(x_e).squeeze(-1), net(x_p).squeeze(-1)).item()

    train = bce(x_expert[:n_e], x_agent[:n_p])
    return bce(x_expert[n_e:], x_agent[n_p:]), train


def check_args(args: Args, out: Path, ck_path: Path) -> None:
    """Refuse bad arguments before the checkpoint is read."""
    refuse_existing([out], args.force)
    if not ck_path.exists():
        raise ma.UsageError(f"{ck_path} does not exist")
    if args.split not in ("trajectories", "transitions"):
        raise ma.UsageError(f"unknown --split {args.split!r}; choose trajectories or transitions")
    updates = list(args.extra_wm_updates)
    if updates != sorted(updates) or min(updates) < 0:
        raise ma.UsageError("--extra-wm-updates must be ascending and >= 0")


@dataclasses.dataclass
class Run:
    """The probed run: its resolved arguments, world model, replay buffer and demonstrations."""
    a: av.Args
    n_actions: int
    wm: ma.WorldModel
    buf: ma.SequenceBuffer
    demos: ma.SequenceBuffer
    # (agent_train, agent_test, expert_train, expert_test) of the trajectory split; None with
    # --split transitions
    splits: tuple | None


def load_run(args: Args, ck_path: Path) -> Run:
    """A meirl run's checkpoint and demonstrations, split for --split; torch is seeded with
    --seed."""
    ck = ma.read_run_checkpoint(ck_path, "cpu")
    if ck["args"].get("method", "meirl") != "meirl":
        raise ma.UsageError(f"{ck_path} is a {ck['args']['method']} run; the probe needs a meirl "
                            "run's world model")
    fields = {f.name for f in dataclasses.fields(av.Args)}
    a = av.resolve(av.Args(**{k: v for k, v in ck["args"].items() if k in fields}))
    seeded(args.seed)
    demo_dir = Path(args.demo_dir or a.demo_dir or ROOT / "experts" / "atari" / f"{a.game}-v5")
    env = ma.make_env(a.game, 0)
    n_actions = int(env.action_space.n)
    env.close()
    # the run's own observation pipeline: a run trained on last-frame observations is probed
    # against such demos
    demos = an.load_demos(demo_dir, a.game, n_actions, a.num_expert_trajs)
    buf = ma.SequenceBuffer(a.buffer_size)
    buf.load(ck["buffer"])
    wm = ma.WorldModel(n_actions, a)
    wm.load_state_dict(ck["wm"])
    splits = split_buffers(buf, demos) if args.split == "trajectories" else None
    return Run(a, n_actions, wm, buf, demos, splits)


def train_world_model(run: Run, opt, done: int, target: int, rng, t0: float) -> tuple[int, list]:
    """World-model gradient steps on the replay + demos (the run's batch, clip and KL loss) from
    `done` up to `target`; returns `target` and each step's (image NLL, KL)."""
    a = run.a

    def kl_loss(p, q):
        return av.kl_balanced_loss(p, q, a.kl_balance, a.free_nats, a.free_nats_per_step,
                                   a.free_nats_prior)

    m, done0, t_wm = [], done, time.time()
    while done < target:
        pb = tensors(run.buf.sample_sequences(a.batch_size, a.sequence_length, rng))
        eb = tensors(run.demos.sample_sequences(a.batch_size, a.sequence_length, rng))
        _, mm, _, _ = ma.world_model_step(run.wm, opt, pb, eb, run.n_actions, a.wm_grad_clip,
                                          kl_loss=kl_loss, kl_scale=a.kl_scale)
        m.append((mm["image_nll"], mm["kl"]))
        done += 1
        if done % 250 == 0 or done == target:
            rate = (done - done0) / max(time.time() - t_wm, 1e-9)
            print(f"[{time.time() - t0:.0f}s] world-model update {done}/{target}, "
                  f"ETA {(target - done) / rate / 60:.0f} min to the next probe", flush=True)
    return done, m


def probe_features(args: Args, run: Run):
    """(agent features, expert features, n_p, n_e): the same probe sequences at every point (a
    fixed rng per side). With the trajectory split the first n_p / n_e rows are the training
    parts, so the classifier is tested on demonstrations (and replay blocks) it never saw; with
    random transitions n_p = n_e = None."""
    def side(buf, batches, seed):
        return features(run.wm, buf, run.a, run.n_actions, batches, np.random.default_rng(seed))

    if run.splits is None:
        p = side(run.buf, args.probe_batches, args.seed + 1)
        e = side(run.demos, args.probe_batches, args.seed + 2)
        return p, e, None, None
    held = max(1, args.probe_batches // 4)
    sizes = (args.probe_batches, held, args.probe_batches, held)
    parts = [side(b, n, args.seed + 1 + i) for i, (b, n) in enumerate(zip(run.splits, sizes))]
    p = {k: torch.cat([parts[0][k], parts[1][k]]) for k in parts[0]}
    e = {k: torch.cat([parts[2][k], parts[3][k]]) for k in parts[2]}
    return p, e, len(parts[0]["a"]), len(parts[2]["a"])


def probe_row(args: Args, run: Run, target: int, m: list, i: int, t0: float) -> dict:
    """Probe i (0-based) after `target` further world-model updates: fresh classifiers on each
    input of the features (and, at the first probe, on frames), held-out and training BCE."""
    p, e, n_p, n_e = probe_features(args, run)
    onehot = lambda d: F.one_hot(d["a"], run.n_actions).float()  # noqa: E731
    inputs = {"feat": lambda d: d["feat"],
              "feat+action": lambda d: torch.cat([d["feat"], onehot(d)], -1),
              "z": lambda d: d["z"], "action": onehot}
    row = dict(extra_wm_updates=target, transitions_agent=len(p["a"]),
               transitions_expert=len(e["a"]),
               image_nll=float(np.mean(m[-250:], 0)[0]) if m else float("nan"),
               kl=float(np.mean(m[-250:], 0)[1]) if m else float("nan"))
    print(f"[{time.time() - t0:.0f}s] probe {i + 1}/{len(args.extra_wm_updates)}: "
          f"{len(inputs)} classifiers x {args.classifier_steps} steps", flush=True)
    a = run.a
    for name, fn in inputs.items():
        test, train = held_out_bce(fn(p), fn(e), a.dense_units, a.mlp_layers,
                                   args.classifier_steps, args.lr, args.seed, n_p, n_e)
        row[f"bce_{name}"], row[f"train_bce_{name}"] = round(test, 4), round(train, 4)
    row["bce_frames"] = row["train_bce_frames"] = ""
    if args.frames_classifier and i == 0:
        # random transitions: the same buffers for training and testing
        bufs = run.splits or (run.buf, run.buf, run.demos, run.demos)
        test, train = held_out_bce_frames(*bufs, a, args.classifier_steps, args.lr, args.seed)
        row["bce_frames"], row["train_bce_frames"] = round(test, 4), round(train, 4)
    return row


def write_rows(out: Path, rows: list[dict]) -> None:
    """The CSV, written whole or not at all."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    with open(tmp, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    tmp.replace(out)


def main(args: Args) -> list[dict]:
    out, ck_path = Path(args.out), Path(args.run_dir) / "checkpoint.pt"
    check_args(args, out, ck_path)
    run = load_run(args, ck_path)
    opt = torch.optim.Adam(run.wm.parameters(), lr=run.a.wm_lr, eps=1e-5)
    train_rng = np.random.default_rng(args.seed)
    rows, done, t0 = [], 0, time.time()
    for target in args.extra_wm_updates:
        done, m = train_world_model(run, opt, done, target, train_rng, t0)
        rows.append(probe_row(args, run, target, m, len(rows), t0))
        print(f"[{time.time() - t0:.0f}s] " + " ".join(f"{k} {v}" for k, v in rows[-1].items()),
              flush=True)
    write_rows(out, rows)
    print(f"wrote {out} (chance BCE {CHANCE:.3f})")
    return rows


def cli(argv: list[str] | None = None) -> int:
    """Entry point: bad input -> one line on stderr and exit status 2."""
    return run_cli(main, Args, argv)


if __name__ == "__main__":
    sys.exit(cli())
