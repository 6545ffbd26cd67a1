"""Plant plausible bugs, one at a time, and check that the grading tests catch each.

    python tools/mutants.py                 # every bug in MUTANTS (two halves side by side, one thread each: 15 min)
    python tools/mutants.py --only td- tt-  # the bugs whose name starts with one of these prefixes
    python tools/mutants.py --list          # the bugs, without running anything

Each bug is a small text substitution in one module (the text must occur exactly once) together with the test
file that must catch it. For each, the repository's Python files are copied to a temporary folder, the bug is
applied there, and that test file runs with `pytest -x`; a failing test means the bug was caught. Prints one line
per bug and a table (the one on docs/assignments.md) at the end; exits 1 if any bug survived. Not part of CI.
"""

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))

# (name, module, old text, new text, test file, what the bug is)
MUTANTS = [
    # dreamer.py
    ("dr-kl-swapped", "dreamer.py", 'kl_loss(states["post"], states["prior"]', 'kl_loss(states["prior"], states["post"]',
     "test_dreamer.py", "kl_loss(prior, post) at the world-model call site"),
    ("dr-free-each", "dreamer.py", "latent_dist(p, latent, classes)).mean()",
     "latent_dist(p, latent, classes)).clamp(min=free).mean()", "test_dreamer.py",
     "free nats clamp each KL, then average"),
    ("dr-weights-shift", "dreamer.py", 'torch.cat([start["cont"][None], discount[:-1]])',
     'torch.cat([start["cont"][None], discount[1:]])', "test_dreamer.py", "actor/critic weights from discount[1:]"),
    ("dr-cont-at-s_t", "dreamer.py", "torch.sigmoid(self.wm.cont(feats[1:]))", "torch.sigmoid(self.wm.cont(feats[:-1]))",
     "test_dreamer.py", "continuation read at s_t instead of s_{t+1}"),
    ("dr-reset-keeps-action", "dreamer.py", "prev_action[:, t] * keep, embed[:, t]", "prev_action[:, t], embed[:, t]",
     "test_dreamer.py", "the RSSM reset keeps the previous action"),
    ("dr-acting-state-kept", "dreamer.py", "state, ep_return = agent.initial_state(device), 0.0",
     "state, ep_return = state, 0.0", "test_dreamer.py", "acting state kept across an episode end"),
    ("dr-reset-row-not-first", "dreamer.py", "obs, _ = env.reset()\n            replay.add(obs, np.zeros(act_dim), 0.0, 1.0, 1.0)",
     "obs, _ = env.reset()\n            replay.add(obs, np.zeros(act_dim), 0.0, 1.0, 0.0)", "test_dreamer.py",
     "reset rows stored with is_first = 0"),
    ("dr-lambda-v_t", "dreamer.py", "((1 - lambda_) * values[t + 1] + lambda_ * R)",
     "((1 - lambda_) * values[t] + lambda_ * R)", "test_dreamer.py", "lambda-return bootstraps from v_t"),
    ("dr-balance-swapped", "dreamer.py", "lhs, rhs = kl(post.detach(), prior), kl(post, prior.detach())",
     "lhs, rhs = kl(post, prior.detach()), kl(post.detach(), prior)", "test_dreamer.py",
     "KL balancing gives the posterior the prior's share"),
    ("dr-baseline-shift", "dreamer.py", "objective = logp * (returns - value[:-1]).detach()",
     "objective = logp * (returns - value[1:]).detach()", "test_dreamer.py",
     "REINFORCE baseline v(s_{t+1}) instead of v(s_t)"),
    ("dr-posterior-mode", "dreamer.py", "return h, self.sample(post, mode=not sample), post, prior",
     "return h, self.sample(post, mode=sample), post, prior", "test_dreamer.py",
     "the posterior's mode where a sample is due"),
    ("dr-straight-through", "dreamer.py", "+ (probs - probs.detach())  # forward value", "# forward value",
     "test_dreamer.py", "straight-through sample without the gradient path"),
    ("dr-open-loop-posterior", "benchmarks/transdreamer_vs_dreamer.py", "h, z, _ = rssm.img_step(h, z, prev, sample=False)",
     "h, z, _ = rssm.img_step(h, z, prev, sample=True)", "test_dreamer.py",
     "open-loop figure samples the prior instead of its mode"),
    # transdreamer.py
    ("td-kl-swapped", "transdreamer.py", 'kl_loss(states["post"], states["prior"]',
     'kl_loss(states["prior"], states["post"]', "test_transdreamer.py", "kl_loss(prior, post) at the call site"),
    ("td-free-each", "transdreamer.py", "return td.kl_divergence(dist(q), dist(p)).mean()",
     "return td.kl_divergence(dist(q), dist(p)).clamp(min=free).mean()",
     "test_transdreamer.py", "free nats clamp each KL, then average"),
    ("td-weights-shift", "transdreamer.py", 'torch.cat([start["cont"][None], discount[:-1]])',
     'torch.cat([start["cont"][None], discount[1:]])', "test_transdreamer.py", "weights from discount[1:]"),
    ("td-cont-at-s_t", "transdreamer.py", "torch.sigmoid(self.wm.cont(feats[1:]))",
     "torch.sigmoid(self.wm.cont(feats[:-1]))", "test_transdreamer.py", "continuation read at s_t"),
    ("td-acting-state-kept", "transdreamer.py", "state, ep_return = agent.initial_state(device), 0.0",
     "state, ep_return = state, 0.0", "test_transdreamer.py", "acting history kept across an episode end"),
    ("td-reset-row-not-first", "transdreamer.py",
     "obs, _ = env.reset()\n            replay.add(obs, np.zeros(act_dim), 0.0, 1.0, 1.0)",
     "obs, _ = env.reset()\n            replay.add(obs, np.zeros(act_dim), 0.0, 1.0, 0.0)", "test_transdreamer.py",
     "reset rows stored with is_first = 0"),
    ("td-lambda-v_t", "transdreamer.py", "((1 - lambda_) * values[t + 1] + lambda_ * R)",
     "((1 - lambda_) * values[t] + lambda_ * R)", "test_transdreamer.py", "lambda-return bootstraps from v_t"),
    ("td-balance-swapped", "transdreamer.py", "lhs, rhs = kl(post.detach(), prior), kl(post, prior.detach())",
     "lhs, rhs = kl(post, prior.detach()), kl(post.detach(), prior)", "test_transdreamer.py",
     "KL balancing swapped"),
    ("td-token-action-lag", "transdreamer.py", "torch.cat([z[:, :-1], prev_action[:, 1:]], -1)",
     "torch.cat([z[:, :-1], prev_action[:, :-1]], -1)", "test_transdreamer.py",
     "token [z_t, a_{t-1}] instead of [z_t, a_t]"),
    ("td-mask-not-causal", "transdreamer.py", "causal = torch.ones(L, L, dtype=torch.bool, device=is_first.device).tril()",
     "causal = torch.ones(L, L, dtype=torch.bool, device=is_first.device)", "test_transdreamer.py",
     "attention sees the future"),
    ("td-mask-crosses-episodes", "transdreamer.py", "return (causal & (episode[:, :, None] == episode[:, None, :]))[:, None]",
     "return causal[None, None].expand(len(is_first), 1, L, L)", "test_transdreamer.py",
     "attention crosses an episode start"),
    ("td-history-too-long", "transdreamer.py", "if tokens.shape[1] == self.args.seq_len:",
     "if tokens.shape[1] == self.args.seq_len + 1:", "test_transdreamer.py",
     "acting keeps T tokens, one more than training"),
    ("td-history-token-z", "transdreamer.py", "torch.cat([state[0], torch.cat([z, action], -1)[:, None]], 1)",
     "torch.cat([state[0], torch.cat([z * 0, action], -1)[:, None]], 1)", "test_transdreamer.py",
     "the acting history's token drops z_t"),
    ("td-acting-cache-stale", "transdreamer.py", "return action, (tokens[:, 1:], None)",
     "return action, (tokens[:, 1:], cache)", "test_transdreamer.py",
     "acting keeps its cache after the window moved on"),
    ("td-acting-cache-first-token", "transdreamer.py", "new = tokens if cache is None else tokens[:, -1:]",
     "new = tokens if cache is None else tokens[:, :1]", "test_transdreamer.py",
     "the cached acting step feeds the first token again, not the new one"),
    ("td-start-reads-all-windows", "transdreamer.py", "shared_ok = (own & key_ok[:, None])",
     "shared_ok = (key_ok[:, None].expand(-1, B, -1))", "test_transdreamer.py",
     "an imagination start attends to every window's history, not its own"),
    ("dr-eval-last-batch-full", "dreamer.py", "batch = eval_envs[:episodes - first]", "batch = eval_envs",
     "test_dreamer.py", "batched evaluation's last batch runs every env copy, more episodes than asked"),
    ("td-eval-last-batch-full", "transdreamer.py", "batch = eval_envs[:episodes - first]", "batch = eval_envs",
     "test_transdreamer.py", "batched evaluation's last batch runs every env copy, more episodes than asked"),
    ("dr-discrete-start-ignored", "dreamer.py", "return int(action.argmax()) + int(space.start)",
     "return int(action.argmax())", "test_dreamer.py", "a Discrete space's start is not added"),
    ("td-image-not-transposed", "transdreamer.py", "last = obs.shape[0] not in (1, 3, 4)  # channel-last",
     "last = False  # channel-last", "test_transdreamer.py", "a channel-last image is read as channels-first"),
    # trajectory_transformer.py
    ("tt-bin-edge-lower", "trajectory_transformer.py", 'side="right") - 1', 'side="left") - 1',
     "test_trajectory_transformer.py", "a value on a bin edge goes to the lower bin"),
    ("tt-weights-at-input", "trajectory_transformer.py", "weights[torch.arange(1, bins.shape[1], device=bins.device)",
     "weights[torch.arange(0, bins.shape[1] - 1, device=bins.device)", "test_trajectory_transformer.py",
     "loss weights taken from the input token, not the target"),
    ("tt-action-weight-on-reward", "trajectory_transformer.py",
     "[1.0] * obs_dim + [action_weight] * act_dim + [1.0, 1.0]", "[1.0] * obs_dim + [1.0] * act_dim + [action_weight, 1.0]",
     "test_trajectory_transformer.py", "action weight placed on the reward token"),
    ("tt-no-terminal-value", "trajectory_transformer.py", "rewards[:, t], rewards[:, t + 1] = expected",
     "rewards[:, t] = expected[0]", "test_trajectory_transformer.py", "the plan score drops the terminal value"),
    ("tt-expectation-dims", "trajectory_transformer.py", "self.disc.centers[-2:]", "self.disc.centers[-3:-1]",
     "test_trajectory_transformer.py", "reward and value expectations read one dimension off"),
    ("tt-rtg-includes-r_t", "trajectory_transformer.py",
     "        values[t] = running\n        running = rewards[t] + gamma * running",
     "        running = rewards[t] + gamma * running\n        values[t] = running", "test_trajectory_transformer.py",
     "returns-to-go include r_t"),
    ("tt-loss-over-all-tokens", "trajectory_transformer.py", "/ mask.sum().clamp(min=1)", "/ mask.numel()",
     "test_trajectory_transformer.py", "the loss averages over padding too"),
    ("tt-offsets", "trajectory_transformer.py", "return bins + (positions % D) * n_bins",
     "return bins + (positions % D) * (n_bins - 1)", "test_trajectory_transformer.py", "token offsets overlap"),
    ("tt-beam-parent", "trajectory_transformer.py", "parent, token, logp_sum = (best // n_bins).T, (best % n_bins).T",
     "parent, token, logp_sum = (best % len(candidates)).T, (best // len(candidates)).T", "test_trajectory_transformer.py",
     "beam search reads parent and token from the wrong axis"),
    ("tt-cdf-keeps-tail", "trajectory_transformer.py", "return logits.masked_fill((probs <= cut) & below.any(-1, keepdim=True), -1e9)",
     "return logits.masked_fill((probs < cut) & below.any(-1, keepdim=True), -1e9)", "test_trajectory_transformer.py",
     "the inverse top-p cut keeps the largest dropped bin"),
    ("tt-decode-left-edge", "trajectory_transformer.py",
     "self.centers = 0.5 * (edges[:, 1:] + edges[:, :-1])  # (dims, n_bins)",
     "self.centers = edges[:, :-1].copy()  # (dims, n_bins)", "test_trajectory_transformer.py",
     "decode returns the left edge, not the midpoint"),
    # splt.py
    ("splt-world-major", "splt.py", "plan_score(rewards, args.gamma).view(E, P, W)",
     "plan_score(rewards, args.gamma).view(E, W, P).transpose(1, 2)", "test_splt.py",
     "scores reshaped world-major"),
    ("splt-no-final-value", "splt.py", "rewards[:, t + 1] = v * m.value_std + m.value_mean",
     "rewards[:, t + 1] = 0 * v", "test_splt.py", "the rollout score drops the value V_{h-1}"),
    ("splt-robust-is-max", "splt.py", '"min": lambda r: r.min(1).values', '"min": lambda r: r.max(1).values',
     "test_splt.py", "the robust choice takes the best world, not the worst"),
    ("splt-kl-sign", "splt.py", "(1 - p) * F.logsigmoid(-logits) + math.log(2.0)",
     "(1 - p) * F.logsigmoid(-logits) - math.log(2.0)", "test_splt.py", "Bernoulli KL with -ln 2"),
    ("splt-bit-order", "splt.py", "((k[:, None] >> torch.arange(n_bits - 1, -1, -1)) & 1)",
     "((k[:, None] >> torch.arange(n_bits)) & 1)", "test_splt.py", "latent codes with the bits reversed"),
    ("splt-executed-row", "splt.py", "robust_choice(s, args.aggregate) * len(self.world_codes)", "robust_choice(s, args.aggregate)",
     "test_splt.py", "the executed action from the wrong candidate row"),
    ("splt-rtg-includes-r_t", "splt.py", "        values[t] = running\n        running = rewards[t] + gamma * running",
     "        running = rewards[t] + gamma * running\n        values[t] = running", "test_splt.py",
     "returns-to-go include r_t"),
    # envs.py
    ("env-crash-strict", "envs.py", "crashed = self.lead_x - self.ego_x <= self.crash_dist",
     "crashed = self.lead_x - self.ego_x < self.crash_dist", "test_envs.py", "crash test < instead of <="),
    ("env-collected-collide", "envs.py",
     "ball = next((b for b in range(self.num_balls) if self.visible[b] and self.ball_cells[b] == (row, col)), None)",
     "ball = next((b for b in range(self.num_balls) if self.ball_cells[b] == (row, col)), None)", "test_envs.py",
     "collected balls still collide"),
    ("env-wrong-keeps-progress", "envs.py", "self.visible, self.progress = [True] * self.num_balls, 0",
     "self.visible = [True] * self.num_balls", "test_envs.py", "a wrong ball keeps the progress"),
    ("env-paid-pays-again", "envs.py", "reward = 0.0 if self.paid[self.progress] else 3.0", "reward = 3.0",
     "test_envs.py", "a position that paid pays again in the same round"),
    ("env-car-new-speed", "envs.py",
     "self.ego_x += self.dt * self.ego_v  # position uses the old speed\n"
     "        self.ego_v = float(np.clip(self.ego_v + self.dt * a, 0.0, self.max_v))",
     "self.ego_v = float(np.clip(self.ego_v + self.dt * a, 0.0, self.max_v))\n"
     "        self.ego_x += self.dt * self.ego_v", "test_envs.py", "ego position moved with the new speed"),
    ("env-split-terminals-only", "envs.py", 'ends = np.flatnonzero(data["terminals"] | data["timeouts"]) + 1',
     'ends = np.flatnonzero(data["terminals"]) + 1', "test_envs.py", "episodes not cut at timeouts"),
    ("env-last-row-both", "envs.py", "truncated = truncated or (t == num_steps - 1 and not terminated)",
     "truncated = truncated or t == num_steps - 1", "test_envs.py",
     "a dataset's last row flagged both terminal and timeout"),
    ("env-start-on-goal", "envs.py", "choice(len(self.free_cells), 2, replace=False)",
     "choice(len(self.free_cells), 2, replace=True)", "test_envs.py", "FourRooms may start the agent on its goal"),
    # evaluation, checkpoints and datasets
    ("dr-eval-shares-rng", "dreamer.py", "    with torch.random.fork_rng(devices=[]):\n        torch.manual_seed(seed)\n",
     "    if True:\n        pass\n", "test_dreamer.py", "evaluation draws from the training generator"),
    ("td-eval-shares-rng", "transdreamer.py", "    with torch.random.fork_rng(devices=[]):\n        torch.manual_seed(seed)\n",
     "    if True:\n        pass\n", "test_transdreamer.py", "evaluation draws from the training generator"),
    ("dr-eval-only-trains", "dreamer.py", "    if args.eval_only:  # the checkpoint's weights", "    if False:  # the checkpoint's weights",
     "test_dreamer.py", "--eval-only trains on"),
    ("splt-eval-only-trains", "splt.py", "(step0 if args.eval_only else args.train_steps)", "(args.train_steps)",
     "test_splt.py", "--eval-only trains on"),
    ("tt-eval-only-trains", "trajectory_transformer.py", "(step0 if args.eval_only else args.train_steps)",
     "(args.train_steps)", "test_trajectory_transformer.py", "--eval-only trains on"),
    ("dr-resume-forgets-settings", "dreamer.py",
     'own = RESUMABLE if args.eval_only else ("resume", "run_dir", "threads", "device", "eval_only")',
     "own = RESUMABLE", "test_checkpoints.py", "--resume alone trains to the default budget, not the run's own"),
    ("splt-run-dir-overwritten", "splt.py", "require(not earlier or args.resume", "require(True or args.resume",
     "test_checkpoints.py", "a new run writes over an earlier run's folder"),
    ("tt-run-dir-file-accepted", "trajectory_transformer.py", "require(os.path.isdir(top) and os.access(top, os.W_OK),",
     "require(os.access(top, os.W_OK),", "test_checkpoints.py", "a --run-dir under a file passes, os.makedirs raises"),
    ("dr-speed-over-all-steps", "dreamer.py", "sps = (step - step0) / max(", "sps = step / max(", "test_checkpoints.py",
     "a resumed run's steps/s counts the steps before the resume too"),
    ("td-wall-forgets-earlier-run", "transdreamer.py", "wall = wall0 + time.time() - start", "wall = time.time() - start",
     "test_checkpoints.py", "a resumed run's wall time forgets the run before the resume"),
    ("tt-speed-over-all-updates", "trajectory_transformer.py", "tps = (step - step0) * args.batch_size",
     "tps = step * args.batch_size", "test_checkpoints.py", "a resumed run's tokens/s counts the updates before it"),
    ("splt-speed-over-all-updates", "splt.py", '"steps_per_s": round((step - step0) / (time.time() - start), 2)',
     '"steps_per_s": round(step / (time.time() - start), 2)', "test_checkpoints.py",
     "a resumed run's updates/s counts the updates before it"),
    ("tt-eval-only-replaces-given", "trajectory_transformer.py", 'given = getattr(args, "given", ',
     'given = getattr(args, "no_such_attribute", ', "test_checkpoints.py",
     "--eval-only replaces a flag given at its default value with the checkpoint's"),
    ("dr-eval-only-ignores-checkpoint", "dreamer.py", "and k not in own and k not in given", "and False",
     "test_dreamer.py", "--eval-only ignores the checkpoint's settings"),
    ("td-eval-only-ignores-checkpoint", "transdreamer.py", "and k not in own and k not in given",
     "and False", "test_transdreamer.py", "--eval-only ignores the checkpoint's settings"),
    ("splt-eval-only-ignores-checkpoint", "splt.py", "and k not in own and k not in given", "and False",
     "test_splt.py", "--eval-only ignores the checkpoint's settings"),
    ("tt-eval-only-keeps-default-plan", "trajectory_transformer.py", "and k not in own and k not in given",
     "and k not in own + PLANNING and k not in given", "test_trajectory_transformer.py",
     "--eval-only plans with the defaults, not the checkpoint's"),
    ("splt-planning-flags-refused", "splt.py", "RESUMABLE + (PLANNING if args.eval_only else ())",
     "RESUMABLE", "test_splt.py", "--eval-only refuses --aggregate"),
    ("env-column-scalars", "envs.py", "v = v.reshape(-1) if k in FLAT_KEYS and v.ndim == 2 and v.shape[1] == 1 else v",
     "v = v", "test_envs.py", "(N, 1) rewards and terminals not flattened"),
    # the code between the formulas
    ("dr-target-copy-div", "dreamer.py", "if self.updates % self.args.target_every == 0:",
     "if self.updates // self.args.target_every == 0:", "test_dreamer.py", "slow critic copied with // instead of %"),
    ("td-target-copy-div", "transdreamer.py", "if self.updates % self.args.target_every == 0:",
     "if self.updates // self.args.target_every == 0:", "test_transdreamer.py",
     "slow critic copied with // instead of %"),
    ("dr-truncation-as-end", "dreamer.py", "reward, 0.0 if terminated else 1.0, 0.0)",
     "reward, 0.0 if terminated or truncated else 1.0, 0.0)", "test_dreamer.py",
     "a time-limit truncation stored as a termination"),
    ("td-truncation-as-end", "transdreamer.py", "reward, 0.0 if terminated else 1.0, 0.0)",
     "reward, 0.0 if terminated or truncated else 1.0, 0.0)", "test_transdreamer.py",
     "a time-limit truncation stored as a termination"),
    ("dr-recon-mean-pixels", "dreamer.py", "(wm.decoder(feat) - target).pow(2).flatten(2).sum(-1).mean()",
     "(wm.decoder(feat) - target).pow(2).flatten(2).mean(-1).mean()", "test_dreamer.py",
     "reconstruction averaged instead of summed over pixels"),
    ("dr-kl-balance-default", "dreamer.py", 'kl_balance: float = arg(0.8,', 'kl_balance: float = arg(0.5,',
     "test_dreamer.py", "the default KL balance is not the paper's 0.8"),
    ("td-eta-swapped", "transdreamer.py", "recon + args.eta_reward * reward + args.eta_cont * cont",
     "recon + args.eta_cont * reward + args.eta_reward * cont", "test_transdreamer.py",
     "reward and continuation loss weights swapped"),
    ("td-latest-start-never", "transdreamer.py", "rng.integers(0, C + 1, K)", "rng.integers(0, C, K)",
     "test_transdreamer.py", "the latest allowed imagination start never drawn"),
    ("dr-actor-input-attached", "dreamer.py", "dist = self.actor.dist(feats[-1].detach())",
     "dist = self.actor.dist(feats[-1])", "test_dreamer.py", "the actor's input in imagination keeps its gradient"),
    ("td-actor-input-attached", "transdreamer.py", "dist = self.actor.dist(feats[-1].detach())",
     "dist = self.actor.dist(feats[-1])", "test_transdreamer.py", "the actor's input in imagination keeps its gradient"),
    ("td-imagine-prior-mode", "transdreamer.py", "z = tssm.sample(tssm.prior_net(h))",
     "z = tssm.sample(tssm.prior_net(h), mode=True)", "test_transdreamer.py",
     "imagination feeds the prior's mode back, not a sample"),
    ("td-prefill-action-not-kept", "transdreamer.py", "action = chosen if action is None else",
     "action = chosen if True else", "test_transdreamer.py",
     "the acting state keeps the actor's choice, not the executed prefill action"),
    ("dr-prefill-action-not-kept", "dreamer.py", "action = chosen if action is None else",
     "action = chosen if True else", "test_dreamer.py",
     "the acting state keeps the actor's choice, not the executed prefill action"),
    ("splt-policy-head-from-a", "splt.py", "action = self.action_head(hp[:, 0::2])",
     "action = self.action_head(hp[:, 1::2])", "test_splt.py", "the policy head predicts a_t from the a_t token"),
    ("splt-world-head-from-s", "splt.py", "self.world_out(hw[:, 1::2])", "self.world_out(hw[:, 0::2])",
     "test_splt.py", "the world head predicts from the s_t token, before a_t is seen"),
    ("tt-mask-at-input", "trajectory_transformer.py", "x, y, m = bins[:, :-1], bins[:, 1:], mask[:, 1:]",
     "x, y, m = bins[:, :-1], bins[:, 1:], mask[:, :-1]", "test_trajectory_transformer.py",
     "the loss mask taken at the input token, not the target"),
    ("tt-integer-bins-off", "trajectory_transformer.py", "        for d in integer:  # bin k holds",
     "        for d in []:  # bin k holds", "test_trajectory_transformer.py",
     "integer actions share quantile bins, merging rare ones"),
    ("tt-discrete-start-ignored", "trajectory_transformer.py",
     "return int(np.clip(value, space.start, space.start + space.n - 1))", "return int(np.clip(value, 0, space.n - 1))",
     "test_trajectory_transformer.py", "a Discrete space's start is ignored when the plan's action goes to the env"),
    ("tt-fit-unchecked", "trajectory_transformer.py", "            check_fit(data, args.env_id)",
     "            pass", "test_trajectory_transformer.py", "a dataset is never checked against its env"),
    ("splt-fit-unchecked", "splt.py", "            check_fit(data, args.env_id)", "            pass",
     "test_splt.py", "a dataset is never checked against its env"),
    ("env-lead-stop-plus-dt", "envs.py", "0.5 * self.lead_v * (self.lead_v - self.dt)",
     "0.5 * self.lead_v * (self.lead_v + self.dt)", "test_envs.py", "the lead's stopping distance with + dt"),
    ("env-stopped-lead-brakes-on", "envs.py", "            self.lead_braking = False  # stopped once",
     "            pass  # stopped once", "test_envs.py", "a lead that has stopped keeps braking"),
    ("env-discrete-start", "envs.py", "space.contains(int(a))  # start too", "0 <= int(a) < space.n  # start too",
     "test_envs.py", "the action check ignores a Discrete space's start"),
    ("env-next-obs-required", "envs.py", 'if k != "next_observations" or k in data]', "]", "test_envs.py",
     "next_observations required where nothing reads it"),
    ("tt-penalty-at-timeouts", "trajectory_transformer.py", 'termination_penalty * ep["terminals"]',
     'termination_penalty * (ep["terminals"] | ep["timeouts"])', "test_trajectory_transformer.py",
     "the termination penalty also at timeouts"),
    ("tt-warmup-off-by-one", "trajectory_transformer.py", "return args.lr * (step + 1) / args.warmup",
     "return args.lr * step / args.warmup", "test_trajectory_transformer.py", "the warm-up starts at 0"),
    ("splt-warmup-off-by-one", "splt.py", "return args.lr * (step + 1) / args.warmup",
     "return args.lr * step / args.warmup", "test_splt.py", "the warm-up starts at 0"),
    ("splt-kl-mean-bits", "splt.py", '"kl_policy": bernoulli_kl(out["policy_logits"]).sum(-1).mean()',
     '"kl_policy": bernoulli_kl(out["policy_logits"]).mean(-1).mean()', "test_splt.py",
     "the policy KL averaged over bits instead of summed"),
    ("env-four-rooms-goal-truncated", "envs.py", "truncated = self.steps >= self.max_steps and not reached",
     "truncated = self.steps >= self.max_steps", "test_envs.py",
     "FourRooms: a goal on the last step also truncates"),
    ("tt-batch-beams-mixed", "trajectory_transformer.py",
     "keep = (scores.topk(args.beam_width, 0).indices * E + episode).flatten()",
     "keep = plan_score(rewards, args.gamma).topk(args.beam_width * E).indices", "test_trajectory_transformer.py",
     "batched planning keeps the best beams of all episodes together"),
    ("tt-batch-search-mixed", "trajectory_transformer.py", "flat = candidates.transpose(0, 1).flatten(1)",
     "flat = candidates.flatten(1).view(E, -1)", "test_trajectory_transformer.py",
     "batched beam search ranks candidates across episodes"),
    ("tt-batch-best-mixed", "trajectory_transformer.py",
     "best = plan_score(rewards, args.gamma).view(-1, E).argmax(0) * E + episode",
     "best = plan_score(rewards, args.gamma).view(E, -1).argmax(1) * E + episode", "test_trajectory_transformer.py",
     "each episode's best beam read with the rows taken episode-major"),
    ("tt-value-token-not-fed", "trajectory_transformer.py", "if d == 0 or t < H - 1:", "if d == 0:",
     "test_trajectory_transformer.py", "the planned V token never fed, s' predicted from the reward token"),
    ("tt-placeholders-scored", "trajectory_transformer.py",
     "seqs, _ = beam_search(self.step, logits, cache, n, self.args.beam_width, values)",
     "seqs, _ = beam_search(self.step, logits, cache, n, self.args.beam_width)", "test_trajectory_transformer.py",
     "imitation scores and feeds the value tokens instead of the placeholder"),
    ("tt-placeholder-offset", "trajectory_transformer.py", "values = range(self.act_dim + 1, n, self.D)",
     "values = range(self.act_dim, n, self.D)", "test_trajectory_transformer.py",
     "imitation's placeholder on the reward token instead of the value"),
    ("tt-context-value-bin", "trajectory_transformer.py",
     "self.value_bin0 = int(disc.encode(np.zeros(1), dims=[self.D - 1])[0])", "self.value_bin0 = 0",
     "test_trajectory_transformer.py", "the context's value placeholder is bin 0, not the bin of a zero value"),
    ("splt-diff-target-obs-stats", "splt.py", '"diff": (batch["diff"] - model.diff_mean) / model.diff_std',
     '"diff": (batch["diff"] - model.obs_mean) / model.obs_std', "test_splt.py",
     "the next-state residual z-scored with the states' statistics"),
    ("splt-value-target-reward-std", "splt.py", '"value": (batch["value"] - model.value_mean) / model.value_std',
     '"value": (batch["value"] - model.value_mean) / model.reward_std', "test_splt.py",
     "the return-to-go target scaled by the reward's std"),
    ("tt-head-of-input-token", "trajectory_transformer.py", "heads = self.head[(pos[-L:] + 1) % self.D]",
     "heads = self.head[pos[-L:] % self.D]", "test_trajectory_transformer.py",
     "each output read by the head of its input token's dimension, not the next token's"),
    ("splt-batch-prefix-rows", "splt.py", "pol, wor = rows // R * P + rows % R // W, rows // R * W + rows % W",
     "pol, wor = rows % R // W, rows % W", "test_splt.py", "every episode's candidates read the first episode's context"),
    ("splt-batch-history-kept", "splt.py", "planner.history = [(o[rows], a[rows]) for o, a in planner.history]",
     "pass", "test_splt.py", "an ended episode's rows stay in the planner's history"),
    ("tt-resume-fresh-generator", "trajectory_transformer.py", 'torch.set_rng_state(state["rng"]["torch"])', "pass",
     "test_trajectory_transformer.py", "a resumed run's dropout ignores the checkpoint's torch generator"),
    ("splt-resume-fresh-optimiser", "splt.py", 'opt.load_state_dict(state["opt"])', "pass", "test_splt.py",
     "a resumed run starts AdamW's moments afresh"),
    ("dr-no-grad-clip", "dreamer.py", "nn.utils.clip_grad_norm_(module.parameters(), 100.0)", "pass", "test_dreamer.py",
     "optimiser steps without the gradient clip at norm 100"),
    ("dr-reward-window-at-start", "dreamer.py", "rows = rng.choice(paying, n) - rng.integers(0, seq_len, n)",
     "rows = rng.choice(paying, n) - 0 * rng.integers(0, seq_len, n)", "test_dreamer.py",
     "reward windows always start at their paying row"),
    ("tt-goal-before-last-step", "trajectory_transformer.py", 'goals.append(ep["next_observations"][-1][keep]',
     'goals.append(ep["observations"][-1][keep]', "test_trajectory_transformer.py",
     "the hindsight goal is the cell before the episode's last step"),
    ("tt-decay-on-embeddings", "trajectory_transformer.py", 'p.dim() == 2 and "tok" not in n]', "p.dim() == 2]",
     "test_trajectory_transformer.py", "weight decay on the token embeddings too"),
    ("tt-context-one-short", "trajectory_transformer.py", "context = [contexts[k][-args.context:] for k in live]",
     "context = [contexts[k][-args.context + 1:] if args.context > 1 else [] for k in live]",
     "test_trajectory_transformer.py", "the planner sees one real transition fewer than --context"),
    ("splt-encoder-mean-over-padding", "splt.py", "/ w.sum(1).clamp(min=1)))", "/ w.shape[1]))", "test_splt.py",
     "the encoders' mean divides by the padded window's length"),
    ("dr-actor-std-init", "dreamer.py", "F.softplus(std + 0.5413) + 1e-4", "F.softplus(std) + 1e-4", "test_dreamer.py",
     "the continuous actor starts at std 0.69, not 1"),
    ("dr-pretrain-plus-one", "dreamer.py", "range(args.pretrain if agent.updates == 0 else 1)",
     "range(args.pretrain + 1 if agent.updates == 0 else 1)", "test_dreamer.py", "one pretrain update too many"),
    ("dr-success-every-step", "dreamer.py", 'successes += [float(info.get("success", np.nan))] if done[i] else []',
     'successes += [float(info.get("success", np.nan))]', "test_dreamer.py",
     "evaluation averages success over steps, not episodes"),
    ("td-explore-swapped", "transdreamer.py", "self.actor.dist(feat).sample() if explore else self.actor.mode(feat)",
     "self.actor.mode(feat) if explore else self.actor.dist(feat).sample()", "test_transdreamer.py",
     "acting takes the mode while exploring and samples in evaluation"),
    ("tt-beam-keeps-worst", "trajectory_transformer.py", "scores.topk(args.beam_width, 0).indices",
     "scores.topk(args.beam_width, 0, largest=False).indices", "test_trajectory_transformer.py",
     "the plan keeps the worst-scoring beams"),
    ("tt-protocol-lead-odd", "trajectory_transformer.py", '"lead_stops": i % 2 == 0}) if car',
     '"lead_stops": i % 2 == 1}) if car', "test_trajectory_transformer.py",
     "evaluation's lead stops on odd episodes"),
    ("tt-success-never-read", "trajectory_transformer.py", 'success[k] = float(info.get("success", np.nan))',
     "success[k] = float(np.nan)", "test_trajectory_transformer.py", "evaluation never reads the env's success"),
    ("splt-protocol-lead-odd", "splt.py", '"lead_stops": i % 2 == 0}) if car', '"lead_stops": i % 2 == 1}) if car',
     "test_splt.py", "evaluation's lead stops on odd episodes"),
    ("splt-decay-on-every-matrix", "splt.py", "decay = [m.weight for m in model.modules() if isinstance(m, nn.Linear)]",
     "decay = [p for p in model.parameters() if p.dim() >= 2]", "test_splt.py",
     "weight decay on positions and latent embeddings too"),
    ("splt-action-unclamped", "splt.py", "action = action.clamp(torch.as_tensor(self.space.low",
     "action = action.clamp(-1e9 + 0 * torch.as_tensor(self.space.low", "test_splt.py",
     "planned actions not clipped to the action space"),
    ("dr-posterior-without-h", "dreamer.py", "post = self.post_net(torch.cat([h, embed], -1))",
     "post = self.post_net(torch.cat([h * 0, embed], -1))", "test_dreamer.py", "the posterior sees the frame alone"),
    ("dr-reward-nll-doubled", "dreamer.py", "reward = 0.5 * (wm.reward(feat)", "reward = 1.0 * (wm.reward(feat)",
     "test_dreamer.py", "the reward NLL without its 1/2"),
    ("td-reward-nll-doubled", "transdreamer.py", "reward = 0.5 * (wm.reward(feat)", "reward = 1.0 * (wm.reward(feat)",
     "test_transdreamer.py", "the reward NLL without its 1/2"),
    ("tt-sample-without-cut", "trajectory_transformer.py",
     "tokens.append(torch.multinomial(filter_cdf(logits, self.args.cdf_act).softmax(-1), 1)[:, 0])",
     "tokens.append(torch.multinomial(logits.softmax(-1), 1)[:, 0])", "test_trajectory_transformer.py",
     "--decode sample ignores the --cdf-act cut"),
    ("splt-stats-std-plus-one", "splt.py", "v.mean(0), v.std(0) + 1e-6", "v.mean(0), v.std(0) + 1.0", "test_splt.py",
     "the statistics' std padded by 1, not 1e-6"),
    ("dr-train-return-not-reset", "dreamer.py", "recent_returns, pending_eval = [], {}", "pending_eval = {}",
     "test_dreamer.py", "a log row's return averages every episode so far"),
    ("dr-eval-row-repeated", "dreamer.py", "recent_returns, pending_eval = [], {}", "recent_returns = []",
     "test_dreamer.py", "the last evaluation repeated in every later log row"),
    ("env-car-headway-narrow", "envs.py", "rng.uniform(0.0, 7.0) if headway is None",
     "rng.uniform(0.0, 1.0) if headway is None", "test_envs.py", "the car dataset's drivers all reckless (U(0, 1))"),
    ("env-driver-never-greedy", "envs.py", "self.greedy = bool(rng.random() < 0.5)",
     "self.greedy = bool(rng.random() < 0.0)", "test_envs.py", "the four-rooms data walks at random only"),
    ("env-driver-no-noise", "envs.py", "if not self.greedy or rng.random() < 0.2:", "if not self.greedy:",
     "test_envs.py", "the four-rooms shortest paths without their random moves"),
    ("td-start-always-continues", "transdreamer.py", '"cont": batch["cont"][b, t],',
     '"cont": torch.ones_like(batch["cont"][b, t]),', "test_transdreamer.py",
     "an imagination start on an ended step still weighs 1"),
]


def copy_repo(dest):
    """The Python sources, tests and settings (no docs, runs or checkpoints)."""
    for name in os.listdir(ROOT):
        src = os.path.join(ROOT, name)
        if name.endswith(".py") or name == "pyproject.toml":
            shutil.copy(src, dest)
        elif name in ("tests", "benchmarks"):
            shutil.copytree(src, os.path.join(dest, name), ignore=shutil.ignore_patterns("__pycache__"))


def run_one(mutant, timeout):
    name, module, old, new, test, _ = mutant
    with tempfile.TemporaryDirectory() as tmp:
        copy_repo(tmp)
        path = os.path.join(tmp, module)
        text = open(path).read()
        if text.count(old) != 1:
            return f"not applied: the text occurs {text.count(old)} times in {module}"
        open(path, "w").write(text.replace(old, new))
        cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", os.path.join("tests", test)]
        try:
            done = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True, timeout=timeout,
                                  env=dict(os.environ, PYTEST_DISABLE_PLUGIN_AUTOLOAD="1"))  # none needed
        except subprocess.TimeoutExpired:
            return "caught (timeout)"
        return "caught" if done.returncode != 0 else "survived"


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--only", nargs="*", default=[], help="run only the bugs whose name starts with these")
    p.add_argument("--list", action="store_true", help="print the bugs and exit")
    p.add_argument("--timeout", type=int, default=600, help="seconds per test-file run")
    o = p.parse_args()
    chosen = [m for m in MUTANTS if not o.only or any(m[0].startswith(prefix) for prefix in o.only)]
    if not chosen:
        sys.exit(f"--only: no bug name starts with {', '.join(o.only)}")
    if o.list:
        for m in chosen:
            print(f"{m[0]:28s} {m[1]:28s} {m[4]:32s} {m[5]}")
        return
    rows = []
    for m in chosen:
        start = time.time()
        verdict = run_one(m, o.timeout)
        rows.append((m, verdict))
        print(f"{m[0]:28s} {verdict:10s} ({time.time() - start:.0f} s)", flush=True)
    print("\n| bug | module | test file | result |\n| --- | --- | --- | --- |")
    for (name, module, _, _, test, what), verdict in rows:
        print(f"| {what} (`{name}`) | `{module}` | `tests/{test}` | {verdict} |")
    caught = sum(v.startswith("caught") for _, v in rows)
    print(f"\n{caught} of {len(rows)} bugs caught")
    sys.exit(0 if caught == len(rows) else 1)


if __name__ == "__main__":
    main()
