"""PPO in one file, in CleanRL's style, on blur-env's registered state id.

CleanRL (Huang et al., JMLR 2022) writes each algorithm as one readable file; this is its
``ppo_continuous_action.py`` written again for this task (CleanRL itself is not needed):
Gymnasium's vector env, a 64-64 tanh actor and critic with a state-independent log std, its
own rollout buffer, generalized advantage estimation and the clipped surrogate loss, with
CleanRL's defaults (2048-step rollouts, 10 epochs of 32 minibatches, learning rate 3e-4 falling
linearly to zero, observation and reward normalization). The env is
``TipTiltMirrorVibrationState-v0`` (``--env-id``): the task's env behind the moment EKF, acting
every 10 fast steps, a flat observation of order one, registered by ``import estimators``.

Every finished training episode is one row of the learning curve, ``--csv`` (``global_step,
episodic_return, episodic_length``); at the end the deterministic policy (the actor's mean)
runs ``--eval-episodes`` episodes on held-out seeds (2000, 2001, ...; apart from the
benchmark's and the training's) and their mean return is printed.

    python examples/cleanrl_ppo.py [--total-timesteps 100000] [--seed 1] [--csv ppo_curve.csv]

Needs torch (``pip install "blur-env[rl]"``).
"""

import argparse
import csv
import os
import time

import gymnasium as gym
import numpy as np
import torch
from torch import nn, optim
from torch.distributions.normal import Normal

import estimators  # noqa: F401  (registers the state ids)

HELD_OUT_SEED = 2000


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--env-id", default="TipTiltMirrorVibrationState-v0", help="a registered state id")
    p.add_argument("--seed", type=int, default=1, help="seed of the run (torch, numpy, the envs)")
    p.add_argument("--torch-deterministic", type=int, default=1, choices=(0, 1),
                   help="torch.backends.cudnn.deterministic and deterministic algorithms")
    p.add_argument("--total-timesteps", type=int, default=100_000, help="agent steps of the whole run")
    p.add_argument("--learning-rate", type=float, default=3e-4)
    p.add_argument("--num-envs", type=int, default=1, help="parallel envs (gymnasium's SyncVectorEnv)")
    p.add_argument("--num-steps", type=int, default=2048, help="steps per env per rollout")
    p.add_argument("--anneal-lr", type=int, default=1, choices=(0, 1), help="the learning rate falls to 0")
    p.add_argument("--gamma", type=float, default=0.99)
    p.add_argument("--gae-lambda", type=float, default=0.95)
    p.add_argument("--num-minibatches", type=int, default=32)
    p.add_argument("--update-epochs", type=int, default=10)
    p.add_argument("--norm-adv", type=int, default=1, choices=(0, 1), help="normalize advantages per minibatch")
    p.add_argument("--clip-coef", type=float, default=0.2, help="the surrogate's clip")
    p.add_argument("--clip-vloss", type=int, default=1, choices=(0, 1), help="clip the value loss too")
    p.add_argument("--ent-coef", type=float, default=0.0)
    p.add_argument("--vf-coef", type=float, default=0.5)
    p.add_argument("--max-grad-norm", type=float, default=0.5)
    p.add_argument("--target-kl", type=float, default=None, help="stop an update's epochs past this KL")
    p.add_argument("--max-frames", type=int, default=None, help="camera frames per episode (default: the id's 30)")
    p.add_argument("--eval-episodes", type=int, default=5, help="held-out episodes of the final policy")
    p.add_argument("--csv", default="cleanrl_ppo.csv", help="the learning curve (one row per training episode)")
    args = p.parse_args(argv)
    for name in ("total_timesteps", "num_envs", "num_steps", "num_minibatches", "update_epochs"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if args.max_frames is not None and args.max_frames < 1:
        p.error(f"--max-frames must be >= 1, got {args.max_frames}")
    if args.eval_episodes < 0:
        p.error(f"--eval-episodes must be >= 0, got {args.eval_episodes}")
    args.batch_size = args.num_envs * args.num_steps
    args.minibatch_size = max(1, args.batch_size // args.num_minibatches)
    args.num_iterations = max(1, args.total_timesteps // args.batch_size)
    return args


def make_env(env_id: str, gamma: float, max_frames: int | None):
    """CleanRL's wrappers for continuous control, on one state-id env."""

    def thunk():
        kwargs = {} if max_frames is None else {"max_frames": max_frames}
        env = gym.make(env_id, **kwargs)
        env = gym.wrappers.RecordEpisodeStatistics(env)
        env = gym.wrappers.ClipAction(env)
        env = gym.wrappers.NormalizeObservation(env)
        env = gym.wrappers.TransformObservation(env, lambda obs: np.clip(obs, -10, 10), env.observation_space)
        env = gym.wrappers.NormalizeReward(env, gamma=gamma)
        env = gym.wrappers.TransformReward(env, lambda reward: np.clip(reward, -10, 10))
        return env

    return thunk


def layer_init(layer: nn.Linear, std: float = np.sqrt(2), bias_const: float = 0.0) -> nn.Linear:
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int):
        super().__init__()
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 1), std=1.0),
        )
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, act_dim), std=0.01),
        )
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def get_value(self, x):
        return self.critic(x)

    def get_action_and_value(self, x, action=None):
        mean = self.actor_mean(x)
        std = torch.exp(self.actor_logstd.expand_as(mean))
        probs = Normal(mean, std)
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(x)


def gae(rewards, values, dones, next_value, next_done, gamma: float, lam: float):
    """Generalized advantage estimation, backwards over the rollout:
    ``delta_t = r_t + gamma V(s_{t+1}) (1 - d_{t+1}) - V(s_t)``,
    ``A_t = delta_t + gamma lambda (1 - d_{t+1}) A_{t+1}``; returns ``(A, A + V)``."""
    advantages = torch.zeros_like(rewards)
    last = 0
    steps = rewards.shape[0]
    for t in reversed(range(steps)):
        not_done = 1.0 - (next_done if t == steps - 1 else dones[t + 1])
        next_v = next_value if t == steps - 1 else values[t + 1]
        delta = rewards[t] + gamma * next_v * not_done - values[t]
        advantages[t] = last = delta + gamma * lam * not_done * last
    return advantages, advantages + values


def evaluate(agent: Agent, args, obs_rms, device) -> list[float]:
    """The actor's mean action on held-out seeds, the observation normalized with the training
    statistics (frozen); the task's own rewards (not normalized)."""
    returns = []
    for e in range(args.eval_episodes):
        kwargs = {} if args.max_frames is None else {"max_frames": args.max_frames}
        env = gym.wrappers.NormalizeObservation(gym.make(args.env_id, **kwargs))
        env.obs_rms, env.update_running_mean = obs_rms, False
        obs, _ = env.reset(seed=HELD_OUT_SEED + e)
        total, done = 0.0, False
        while not done:
            with torch.no_grad():
                x = torch.tensor(np.clip(obs, -10, 10), dtype=torch.float32, device=device)[None]
                action = agent.actor_mean(x)[0].cpu().numpy()
            obs, reward, terminated, truncated, _ = env.step(np.clip(action, -1, 1))
            total, done = total + float(reward), terminated or truncated
        returns.append(total)
        env.close()
    return returns


def main(argv=None) -> None:
    args = parse_args(argv)
    rng = np.random.default_rng(args.seed)  # the minibatches' order
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = bool(args.torch_deterministic)
    torch.set_num_threads(1)  # a tiny network: more threads only contend with the env
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")

    envs = gym.vector.SyncVectorEnv([make_env(args.env_id, args.gamma, args.max_frames) for _ in range(args.num_envs)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    assert isinstance(envs.single_action_space, gym.spaces.Box), "only continuous action spaces"
    obs_dim = int(np.prod(envs.single_observation_space.shape))
    act_dim = int(np.prod(envs.single_action_space.shape))
    agent = Agent(obs_dim, act_dim).to(device)
    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)

    obs = torch.zeros((args.num_steps, args.num_envs, obs_dim), device=device)
    actions = torch.zeros((args.num_steps, args.num_envs, act_dim), device=device)
    logprobs = torch.zeros((args.num_steps, args.num_envs), device=device)
    rewards = torch.zeros((args.num_steps, args.num_envs), device=device)
    dones = torch.zeros((args.num_steps, args.num_envs), device=device)
    values = torch.zeros((args.num_steps, args.num_envs), device=device)

    rows, global_step, start = [], 0, time.time()
    next_obs, _ = envs.reset(seed=args.seed)
    next_obs = torch.tensor(next_obs, dtype=torch.float32, device=device)
    next_done = torch.zeros(args.num_envs, device=device)
    for iteration in range(1, args.num_iterations + 1):
        if args.anneal_lr:
            optimizer.param_groups[0]["lr"] = (1.0 - (iteration - 1.0) / args.num_iterations) * args.learning_rate
        for step in range(args.num_steps):  # the rollout
            global_step += args.num_envs
            obs[step], dones[step] = next_obs, next_done
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
            values[step], actions[step], logprobs[step] = value.flatten(), action, logprob
            next_obs, reward, terminated, truncated, infos = envs.step(action.cpu().numpy())
            rewards[step] = torch.tensor(reward, dtype=torch.float32, device=device).view(-1)
            next_obs = torch.tensor(next_obs, dtype=torch.float32, device=device)
            next_done = torch.tensor(np.logical_or(terminated, truncated), dtype=torch.float32, device=device)
            final = infos.get("final_info", {})  # the ended episodes' last infos (same-step autoreset)
            if "episode" in final:  # RecordEpisodeStatistics: the task's own return, not normalized
                for i in np.flatnonzero(final["_episode"]):
                    rows.append((global_step, float(final["episode"]["r"][i]), int(final["episode"]["l"][i])))
                    print(f"global_step={global_step}, episodic_return={rows[-1][1]:.1f}")

        with torch.no_grad():
            advantages, returns = gae(rewards, values, dones, agent.get_value(next_obs).reshape(1, -1),
                                      next_done, args.gamma, args.gae_lambda)
        b_obs, b_logprobs = obs.reshape(-1, obs_dim), logprobs.reshape(-1)
        b_actions, b_advantages = actions.reshape(-1, act_dim), advantages.reshape(-1)
        b_returns, b_values = returns.reshape(-1), values.reshape(-1)

        b_inds = np.arange(args.batch_size)
        for _epoch in range(args.update_epochs):  # the clipped surrogate, minibatch by minibatch
            rng.shuffle(b_inds)
            for lo in range(0, args.batch_size, args.minibatch_size):
                mb = b_inds[lo:lo + args.minibatch_size]
                _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb], b_actions[mb])
                logratio = newlogprob - b_logprobs[mb]
                ratio = logratio.exp()
                with torch.no_grad():
                    approx_kl = ((ratio - 1) - logratio).mean()
                mb_adv = b_advantages[mb]
                if args.norm_adv and len(mb) > 1:
                    mb_adv = (mb_adv - mb_adv.mean()) / (mb_adv.std() + 1e-8)
                pg_loss = torch.max(-mb_adv * ratio,
                                    -mb_adv * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)).mean()
                newvalue = newvalue.view(-1)
                if args.clip_vloss:
                    clipped = b_values[mb] + torch.clamp(newvalue - b_values[mb], -args.clip_coef, args.clip_coef)
                    v_loss = 0.5 * torch.max((newvalue - b_returns[mb]) ** 2, (clipped - b_returns[mb]) ** 2).mean()
                else:
                    v_loss = 0.5 * ((newvalue - b_returns[mb]) ** 2).mean()
                loss = pg_loss - args.ent_coef * entropy.mean() + v_loss * args.vf_coef
                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()
            if args.target_kl is not None and approx_kl > args.target_kl:
                break
        print(f"iteration {iteration}/{args.num_iterations}: SPS {int(global_step / (time.time() - start))}, "
              f"value loss {v_loss.item():.3g}, policy loss {pg_loss.item():.3g}, approx KL {approx_kl.item():.3g}")

    if os.path.dirname(args.csv):
        os.makedirs(os.path.dirname(args.csv), exist_ok=True)
    with open(args.csv, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["global_step", "episodic_return", "episodic_length"])
        writer.writerows(rows)
    obs_rms = envs.envs[0].get_wrapper_attr("obs_rms")
    envs.close()
    print(f"wrote {args.csv} ({len(rows)} episodes, {global_step} agent steps in {time.time() - start:.1f} s)")
    if args.eval_episodes:
        held_out = evaluate(agent, args, obs_rms, device)
        print(f"held-out seeds {HELD_OUT_SEED}..{HELD_OUT_SEED + args.eval_episodes - 1}: mean return "
              f"{np.mean(held_out):.1f} (per episode: {', '.join(f'{r:.1f}' for r in held_out)})")


if __name__ == "__main__":
    main()
