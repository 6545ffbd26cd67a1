"""Memory probe: does a trained world model's prior know which ball pays next once the order has been seen?

    python research/hidden_order_memory_probe.py dreamer checkpoints/dreamer_hidden_order_2balls_seed0.pt
    python research/hidden_order_memory_probe.py transdreamer CHECKPOINT [--cut 8] [--update-docs]
    python research/hidden_order_memory_probe.py dreamer CHECKPOINT --driver agent   # the agent's own episodes

Drives scripted HiddenOrderBalls episodes (`--driver agent`: the agent acts, labelled alike; the checkpoint's
ball count and view; seeds 20000-...): in the first round the expert with memory (envs.hidden_order_expert)
discovers the order by trial; once a round is complete the order has been seen, and from then on, at each
position of the order, the driver steps onto the right ball or, with probability 1/2, onto a wrong one (every ball
reappears and the round restarts). The model filters
the real frames and the driver's actions as it does when acting (Dreamer: the whole episode; TransDreamer: the last
T - 1 tokens) and, at each step onto a ball, reads one step of the prior (what imagination sees: h_t from the
history and the action, z_t ~ p(z_t | h_t), 32 samples) and the reward head on it. Every step onto a ball is
labelled by the reward the environment pays for it:
  right    the next ball of the order, its position not yet paid in this round, a wrong ball still on the grid: +3
  wrong    any other ball: 0 (the round restarts)
  paid     the next ball, but its position already paid in this round (after a wrong ball): 0
  control  the last ball of a round: +3, certain without any memory (only one ball is left)
A model that remembers the order predicts about 3 on right steps and 0 on wrong ones after the first round; one
without memory cannot tell them apart; the control row shows whether it predicts a certain reward at all. The
history cut reads the same steps with the model's memory cut to the last `--cut` rows (TransDreamer: that many
tokens of context; Dreamer: re-filtered from a zero state `--cut` steps back): separation that memory explains is
the part that disappears under the cut. The last columns read the reward head on posterior samples instead (the
frame x_t seen): a low prior beside a high posterior is a prior that does not foresee the reward, a low posterior
a reward head that does not know it; and on the prior's mode (each categorical's most likely class): a high mode
beside a low sample mean is a prior whose likeliest outcome is right but whose samples spread. The frame errors
(squared error per pixel in [0, 1] of the decoded frame against x_t) of the prior's mode beside the posterior's
say whether the prior foresees the frame the step leads to. Writes
runs/memory_probe/{algo}_{n}balls_seed{k}.txt; --update-docs writes
research/hidden_order_memory/{algo}/memory_probe_{n}balls_seed{k}.txt
instead (--tag NAME adds _NAME to the name).
"""

import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))  # run as a script from anywhere

import envs  # noqa: E402
from envs import hidden_order_expert, step_towards  # noqa: E402

NONE, RIGHT, WRONG, PAID, CONTROL = range(5)  # the label of a row: what the step into it did
PAD = 128  # rows of empty episode starts before the first episode: any window up to PAD rows stays in the data


def label(u, action):
    """The label of the step `action` from the unwrapped env's state before it (see the module docstring)."""
    row = min(max(u.agent_cell[0] + envs.MOVES[action][0], 0), u.size - 1)
    col = min(max(u.agent_cell[1] + envs.MOVES[action][1], 0), u.size - 1)
    ball = next((b for b in range(u.num_balls) if u.visible[b] and u.ball_cells[b] == (row, col)), None)
    if ball is None:
        return NONE
    if ball != u.order[u.progress]:
        return WRONG
    if u.progress == u.num_balls - 1:
        return CONTROL
    return PAID if u.paid[u.progress] else RIGHT


def drive(env, episodes, seed=20_000, random_share=0.0, delay_share=0.0, delay=(32, 48), policy=None):
    """Scripted episodes as replay rows (x_t, a_{t-1}, r_t, c_t, is_first_t) after PAD empty episode starts,
    with each row's label, first-round flag, position in the order and steps since the last completed round
    (-1: none yet). After the first round, `random_share` of the actions are uniformly random, and after
    `delay_share` of the completed rounds the driver wanders for delay[0]-delay[1] steps without touching a
    ball, so that the evidence of that round is older than a 31-step context. `policy` (reset(), then obs ->
    action) drives every step instead, labelled alike."""
    u, A, rng = env.unwrapped, env.action_space.n, np.random.default_rng(seed)
    cols = {k: [] for k in ("obs", "prev_action", "reward", "cont", "is_first", "label", "first", "position",
                            "since")}

    def add(obs, action, reward, first_row, lab=NONE, first=False, position=-1, since=-1):
        for k, v in zip(cols, (obs, np.eye(A)[action] if action is not None else np.zeros(A), reward, 1.0,
                               float(first_row), lab, first, position, since)):
            cols[k].append(v)

    for _ in range(PAD):
        add(np.zeros(env.observation_space.shape, np.uint8), None, 0.0, True)
    for episode in range(episodes):
        obs, _ = env.reset(seed=seed + episode)
        expert = hidden_order_expert(env, memory=True, seed=seed + episode)
        add(obs, None, 0.0, True)
        done, last_round, target, wander = False, None, None, 0
        policy.reset() if policy else None
        while not done:
            if policy:
                action = policy(obs)
            elif u.rounds == 0:
                action = expert(obs)
            elif wander > 0:  # a delay: random moves that land on no ball
                balls = {u.ball_cells[b] for b in range(u.num_balls) if u.visible[b]}
                safe = [a for a in range(A) if (min(max(u.agent_cell[0] + envs.MOVES[a][0], 0), u.size - 1),
                                                min(max(u.agent_cell[1] + envs.MOVES[a][1], 0), u.size - 1))
                        not in balls]
                action, wander = int(rng.choice(safe)), wander - 1
            elif rng.random() < random_share:
                action = int(rng.integers(A))
            else:
                if target is None or not u.visible[target]:
                    right = u.order[u.progress]
                    wrong = [b for b in range(u.num_balls) if u.visible[b] and b != right]
                    target = int(rng.choice(wrong)) if wrong and rng.random() < 0.5 else right
                action, _ = step_towards(u, u.ball_cells[target])
            lab, first, position = label(u, action), u.rounds == 0, u.progress
            since = -1 if last_round is None else u.steps - last_round
            if lab != NONE:
                target = None
            rounds = u.rounds
            obs, reward, terminated, truncated, _ = env.step(action)
            if u.rounds > rounds:
                last_round = u.steps
                if rng.random() < delay_share:
                    wander = int(rng.integers(delay[0], delay[1] + 1))
            add(obs, action, reward, False, lab, first, position, since)
            done = terminated or truncated
    return {k: np.array(v, np.uint8 if k == "obs" else None) for k, v in cols.items()}


class AgentPolicy:
    """The agent's own actions, sampled as when it collects its data (`--driver agent`)."""

    def __init__(self, module, agent, env):
        self.module, self.agent, self.env = module, agent, env

    def reset(self):
        self.state = self.agent.initial_state("cpu")

    @torch.no_grad()
    def __call__(self, obs):
        action, self.state = self.agent.act(torch.as_tensor(self.module.as_obs(obs))[None], self.state, explore=True)
        return int(self.module.to_env_action(action, self.env.action_space))


def acting_length(algo, agent):
    """Rows a model sees when it acts: Dreamer filters the whole episode, TransDreamer the last T - 1 tokens."""
    return PAD if algo == "dreamer" else agent.args.seq_len


@torch.no_grad()
def prior_rewards(algo, agent, data, rows, length, samples=32, chunk=256, seen=False, mode=False, frames=False):
    """Mean reward head over `samples` one-step prior samples at each row of `rows` (predicting r_t before x_t
    is seen; `seen`: posterior samples, x_t seen; `mode`: the prior's mode, each categorical's most likely
    class; `frames`: the decoded frame's squared error per pixel against x_t instead of the reward), the model
    filtering the `length` rows up to it: windows of the data as in training."""
    wm = agent.wm
    core = wm.rssm if algo == "dreamer" else wm.tssm
    needed = np.unique((np.asarray(rows)[:, None] - length + 1 + np.arange(length)).ravel())
    embed = torch.zeros(len(data["obs"]), wm.encoder(torch.as_tensor(data["obs"][:1])).shape[-1])
    for i in range(0, len(needed), 2048):  # encode each needed frame once
        part = needed[i:i + 2048]
        embed[part] = wm.encoder(torch.as_tensor(data["obs"][part]))
    out = []
    for i in range(0, len(rows), chunk):
        idx = np.asarray(rows[i:i + chunk])[:, None] - length + 1 + np.arange(length)  # (N, L)
        states = core.observe(embed[idx], torch.as_tensor(data["prev_action"][idx]).float(),
                              torch.as_tensor(data["is_first"][idx]).float())
        h, prior = states["h"][:, -1], states["post" if seen else "prior"][:, -1]
        z = core.sample(prior, mode=True)[None] if mode else core.sample(prior.expand(samples, -1, -1))  # (S, N, z)
        feat = torch.cat([h.expand(len(z), -1, -1), z], -1)
        if frames:  # pixels in [0, 1]
            x = torch.as_tensor(data["obs"][idx[:, -1]]).float() / 255.0
            out.append((wm.decoder(feat.flatten(0, 1)).unflatten(0, feat.shape[:2]) - x).pow(2).flatten(2).mean((0, 2)))
        else:
            out.append(wm.reward(feat).squeeze(-1).mean(0))
    return torch.cat(out).numpy() if out else np.zeros(0)


def probe_rows(data, num_balls, cap=None, seed=0):
    """{name: rows} of the probe's groups (after the first round unless named so); at most `cap` rows each."""
    lab, first, pos, since = data["label"], data["first"].astype(bool), data["position"], data["since"]
    later = ~first
    groups = {"first round, right": first & (lab == RIGHT), "first round, wrong": first & (lab == WRONG),
              "right": later & (lab == RIGHT), "wrong": later & (lab == WRONG), "paid": later & (lab == PAID),
              "control": lab == CONTROL}
    for k in range(num_balls - 1):
        groups[f"right, position {k + 1}"] = later & (lab == RIGHT) & (pos == k)
        groups[f"wrong, position {k + 1}"] = later & (lab == WRONG) & (pos == k)
    for low, high in ((0, 10), (10, 20), (20, 40), (40, 100)):
        window = later & (since >= low) & (since < high)
        groups[f"right, {low}-{high} steps since a round"] = window & (lab == RIGHT)
        groups[f"wrong, {low}-{high} steps since a round"] = window & (lab == WRONG)
    rng = np.random.default_rng(seed)
    out = {}
    for name, mask in groups.items():
        rows = np.flatnonzero(mask)
        out[name] = np.sort(rng.choice(rows, cap, replace=False)) if cap and len(rows) > cap else rows
    return out


def read_probe(algo, agent, data, num_balls, cut, cap=None, seen=False):
    """{group: (mean prediction with the acting context, with the history cut, steps[, on the posterior, on the
    prior's mode, the frame error of the prior's mode, of the posterior's mode])}."""
    torch.manual_seed(0)  # the posterior and prior samples: the same table on every run
    full, out, groups = acting_length(algo, agent), {}, probe_rows(data, num_balls, cap)
    for name, rows in groups.items():
        if len(rows) == 0:
            out[name] = (float("nan"), float("nan"), 0) + ((float("nan"),) * 4 if seen else ())
            continue
        out[name] = (float(prior_rewards(algo, agent, data, rows, full).mean()),
                     float(prior_rewards(algo, agent, data, rows, cut).mean()), len(rows))
        if seen:  # the same context, the frame x_t seen: does the reward head know the reward at all?
            out[name] += (float(prior_rewards(algo, agent, data, rows, full, seen=True).mean()),)
    for name, rows in groups.items() if seen else ():  # the modes last: the sampled columns as without them
        if len(rows):
            out[name] += tuple(float(prior_rewards(algo, agent, data, rows, full, seen=post, mode=True, frames=fr)
                                     .mean()) for post, fr in ((False, False), (False, True), (True, True)))
    return out


TRUE_REWARD = {"right": 3, "wrong": 0, "paid": 0, "control": 3}


def report(groups, cut):
    lines = [f"| steps onto a ball (true reward) | predicted reward | with the history cut to {cut} rows | steps "
             "| posterior (frame seen) | prior's mode | frame error: prior's mode | posterior's mode |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, (full, short, n, seen, mode, err_prior, err_post) in groups.items():
        kind = name.split(",")[1].strip() if name.startswith("first round") else name.split(",")[0]
        where = name if name.startswith("first round") else f"after the first round, {name}"
        if name == "control":
            where = "control: the last ball of a round (certain without memory)"
        lines.append(f"| {where} (+{TRUE_REWARD[kind]}) | {full:.2f} | {short:.2f} | {n} | {seen:.2f} | "
                     f"{mode:.2f} | {err_prior:.4f} | {err_post:.4f} |".replace("(+0)", "(0)"))
    sep = groups["right"][0] - groups["wrong"][0], groups["right"][1] - groups["wrong"][1]
    lines.append(f"\nright minus wrong after the first round: {sep[0]:.2f} (memory would give 3), "
                 f"{sep[1]:.2f} with the history cut")
    return "\n".join(lines)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("algo", choices=["dreamer", "transdreamer"])
    p.add_argument("checkpoint")
    p.add_argument("--episodes", type=int, default=100, help="scripted episodes")
    p.add_argument("--cut", type=int, default=8, help="rows of history under the cut")
    p.add_argument("--update-docs", action="store_true", help="write to research/hidden_order_memory/, not runs/")
    p.add_argument("--tag", default="", help="adds _TAG to the output's name")
    p.add_argument("--driver", choices=["scripted", "agent"], default="scripted",
                   help="who acts: the scripted driver, or the agent itself (sampled actions; tag _agent)")
    o = p.parse_args()
    if o.episodes < 1 or not 1 <= o.cut <= PAD:
        sys.exit(f"--episodes must be positive and --cut in 1..{PAD}")
    if not os.path.isfile(o.checkpoint):
        sys.exit(f"checkpoint: no file at {o.checkpoint!r}")
    from benchmarks.transdreamer_vs_dreamer import load_agent

    module, agent, env, _ = load_agent(o.algo, o.checkpoint)
    if agent.args.env_id != "HiddenOrderBalls-v0":
        sys.exit(f"checkpoint: {o.checkpoint} was trained on {agent.args.env_id}, not HiddenOrderBalls-v0")
    n = env.unwrapped.num_balls
    torch.manual_seed(0)
    data = drive(env, o.episodes, policy=AgentPolicy(module, agent, env) if o.driver == "agent" else None)
    groups = read_probe(o.algo, agent, data, n, o.cut, seen=True)
    who = "scripted" if o.driver == "scripted" else "the agent's own (sampled actions)"
    text = (f"Memory probe, {o.algo}, {o.checkpoint}: one prior step's predicted reward (mean of 32 samples), "
            f"{o.episodes} episodes with {n} balls, {who}\n\n" + report(groups, o.cut))
    print(text)
    root = os.path.join(os.path.dirname(__file__), "..")
    tag = "".join(f"_{t}" for t in (o.tag, "agent" if o.driver == "agent" else "") if t)
    name = f"{n}balls{tag}_seed{agent.args.seed}.txt"
    out = (os.path.join(root, "research", "hidden_order_memory", o.algo, f"memory_probe_{name}") if o.update_docs
           else os.path.join(root, "runs", "memory_probe", f"{o.algo}_{name}"))
    os.makedirs(os.path.dirname(out), exist_ok=True)
    with open(out, "w") as f:
        f.write(text + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
