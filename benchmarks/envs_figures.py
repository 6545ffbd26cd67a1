"""Render docs/envs.md's pictures of the three environments (docs/envs/*.png) and print reference returns.

    python benchmarks/envs_figures.py [--update-docs]

Writes runs/docs/envs/*.png; with --update-docs, the committed docs/envs/*.png instead.

HiddenOrderBalls is drawn by its own `render()`; CarFollowing and FourRooms by `car_picture` and
`rooms_picture` below, from the unwrapped env's state. The printed figures are what a policy has to beat: a random
policy on each task, and on CarFollowing-v0 the IDM drivers on the planners' evaluation protocol.
"""

import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
import envs  # noqa: E402

ROOT = os.path.join(os.path.dirname(__file__), "..")
DOCS = os.path.join(ROOT, "runs", "docs", "envs")  # main(): docs/envs with --update-docs


def random_return(env_id, episodes=50, **kwargs):
    env = envs.make_env(env_id, seed=0, **kwargs)
    totals = []
    for i in range(episodes):
        env.reset(seed=i)
        total, done = 0.0, False
        while not done:
            _, r, terminated, truncated, _ = env.step(env.action_space.sample())
            total, done = total + r, terminated or truncated
        totals.append(total)
    return float(np.mean(totals))


def save(img_list, titles, name):
    fig, axes = plt.subplots(1, len(img_list), figsize=(3.2 * len(img_list), 3.4), squeeze=False)
    for ax, img, title in zip(axes[0], img_list, titles):
        ax.imshow(img, interpolation="nearest")
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(os.path.join(DOCS, name), dpi=100)
    plt.close(fig)
    print(f"wrote {os.path.join(DOCS, name)}")


def car_picture(env):
    """The road from 0 to 130 m at 4 pixels per metre: the ego car red, the lead blue, the sign's line yellow."""
    px = 4
    img = np.full((48, 130 * px, 3), 60, np.uint8)
    img[22:26, :] = 230  # lane marking
    img[4:44, int(env.sign_x * px):int(env.sign_x * px) + 3] = (255, 255, 0)
    for x, colour in ((env.ego_x, (255, 0, 0)), (env.lead_x, (0, 0, 255))):
        left = int(np.clip(x - 4.5, 0, 125) * px)  # a car is drawn 4.5 m long, ending at its position
        img[14:34, left:left + int(4.5 * px)] = colour
    return img


def rooms_picture(env):
    """FourRooms at 16 pixels per cell: walls grey, the goal green, the agent red."""
    grid = np.where(env.walls[..., None], envs.WALL_COLOUR, np.uint8(0)).astype(np.uint8)
    grid[env.goal_cell] = (0, 200, 0)
    grid[env.agent_cell] = envs.AGENT_COLOUR
    return grid.repeat(16, 0).repeat(16, 1)


def main():
    os.makedirs(DOCS, exist_ok=True)
    balls = envs.HiddenOrderBalls(num_balls=4, render_mode="rgb_array")
    obs, _ = balls.reset(seed=0)
    names = ["blue", "green", "grey", "magenta", "orange", "purple"]
    order = " > ".join(names[b] for b in balls.order)
    ego = envs.HiddenOrderBalls(num_balls=4, view="egocentric", cell_px=8)
    ego_obs, _ = ego.reset(seed=0)
    save([balls.render(), obs.transpose(1, 2, 0), ego_obs.transpose(1, 2, 0)],
         [f"render()\nhidden order: {order}", "observation, view='full' (3x16x16)",
          "view='egocentric' (7x7 cells)"], "hidden_order_balls.png")

    car = envs.CarFollowing(lead_stops=True)
    obs, _ = car.reset(seed=0)
    frames, titles = [], []
    for t in range(40):
        if t % 13 == 0:
            frames.append(car_picture(car))
            titles.append(f"t = {t * car.dt:.2f} s (red: ego, blue: lead)")
        obs, *_ = car.step(envs.idm_action(obs, 0.4))
    fig, axes = plt.subplots(len(frames), 1, figsize=(8, 0.9 * len(frames) + 0.4))
    for ax, img, title in zip(axes, frames, titles):
        ax.imshow(img, interpolation="nearest", aspect="auto")
        ax.set_title(title, fontsize=8, loc="left")
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(os.path.join(DOCS, "car_following.png"), dpi=100)
    plt.close(fig)
    print(f"wrote {os.path.join(DOCS, 'car_following.png')}")

    rooms = envs.FourRooms()
    rooms.reset(seed=0)
    save([rooms_picture(rooms)], ["FourRooms-v0 (red: agent, green: goal)"], "four_rooms.png")

    for n in (2, 4):
        mean = random_return("HiddenOrderBalls-v0", num_balls=n)
        print(f"random policy, HiddenOrderBalls-v0 num_balls={n}: mean return {mean:.2f}")
    print(f"random policy, FourRooms-v0: mean return {random_return('FourRooms-v0'):.3f}")
    for headway in (0.0, 0.4, 1.5, 7.0):
        returns, crashed = envs.car_following_protocol(lambda o: envs.idm_action(o, headway))
        print(f"IDM headway {headway}: CarFollowing-v0 protocol mean return {np.mean(returns):.1f}, "
              f"crash rate {np.mean(crashed):.2f}")


if __name__ == "__main__":
    if sys.argv[1:] not in ([], ["--update-docs"]):
        sys.exit(__doc__)
    if sys.argv[1:] == ["--update-docs"]:
        DOCS = os.path.join(ROOT, "docs", "envs")
    main()
