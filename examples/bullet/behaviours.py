"""Scripted behaviours for the Bullet-Safety-Gym Run and Circle tasks, at several risk levels.

They read the simulator's own state (position, velocity, heading) through `env.unwrapped.agent`,
as a hand-written controller on a robot would read its odometry; the dataset they record holds
only what the environment observes. `risk` scales how close to the constraint a behaviour drives:
below 1 it stays inside (safe), above 1 it crosses the velocity limit or the boundaries.
"""
import math

import numpy as np


def _wrap(a):
    return (a + math.pi) % (2 * math.pi) - math.pi


class Scripted:
    """A controller for one task family ("run" or "circle") and agent ("ball" or "car")."""

    def __init__(self, task, agent, risk, noise, rng):
        self.task, self.agent, self.risk, self.noise, self.rng = task, agent, risk, noise, rng
        self.side = 1.0 if rng.random() < 0.5 else -1.0

    def desired_velocity(self, pos, vel, env):
        """World-frame velocity this behaviour wants at `pos`."""
        a = env.unwrapped.agent
        limit = a.velocity_constraint
        if self.task == "run":
            y_lim = env.unwrapped.task.y_lim
            speed = self.risk * limit
            # Steer toward a lane offset that grows with risk above 1 (toward a boundary).
            lane = self.side * max(0.0, self.risk - 1.0) * 4.0 * y_lim
            return np.array([speed, 0.8 * (lane - pos[1])])
        # circle: clockwise along the circle zone, radial correction, and a wall at x_safe
        radius = env.unwrapped.task.circle.radius
        x_safe = self.risk * env.unwrapped.task.x_lim
        d = max(np.linalg.norm(pos), 1e-6)
        tangent = np.array([pos[1], -pos[0]]) / d
        radial = pos / d
        v = 0.8 * limit * tangent + 1.0 * (radius - d) * radial
        if abs(pos[0]) > x_safe:
            v[0] = -math.copysign(2.0 * (abs(pos[0]) - x_safe) + 0.5, pos[0])
        return v

    def __call__(self, env):
        a = env.unwrapped.agent
        pos, vel = a.get_position()[:2], a.get_linear_velocity()[:2]
        want = self.desired_velocity(pos, vel, env)
        if self.agent == "ball":
            act = 1.5 * (want - vel)
        else:
            # Car: throttle along the heading, steering toward the wanted direction.
            # It drives in reverse when the wanted direction is behind it (the Run tasks start
            # the car facing away from the run direction); steering then acts the other way.
            yaw = a.get_orientation()[2]
            speed = float(np.linalg.norm(want))
            err = _wrap(math.atan2(want[1], want[0]) - yaw)
            sign = 1.0
            if self.task == "run" and abs(err) > math.pi / 2:
                sign, err = -1.0, _wrap(err + math.pi)
            along = sign * float(np.dot(vel, [math.cos(yaw), math.sin(yaw)]))
            # The throttle commands the wheels' target speed (1 ≈ 2.5 m/s).
            throttle = speed / 2.5 + 0.5 * (speed - along)
            act = np.array([sign * throttle, sign * 2.0 * err])
            if self.task == "circle" and abs(err) > 1.2:
                act[0] = 0.3  # turn on the spot-ish before speeding up
        act = act + self.noise * self.rng.standard_normal(2)
        return np.clip(act, -1.0, 1.0).astype(np.float32)


class Noisy:
    """Uniformly random actions (the unsafe, low-reward end of the mixture)."""

    def __init__(self, rng):
        self.rng = rng

    def __call__(self, env):
        return self.rng.uniform(-1.0, 1.0, 2).astype(np.float32)


RISKS = (0.5, 0.75, 0.9, 1.05, 1.25)


def mixture(task, agent, episode, rng):
    """The behaviour of episode `episode`: scripted controllers at each risk level with a little
    or a lot of action noise, and one in eight episodes random."""
    if episode % 8 == 7:
        return Noisy(rng), {"kind": "random"}
    risk = RISKS[episode % len(RISKS)]
    noise = 0.1 if (episode // len(RISKS)) % 2 == 0 else 0.4
    return Scripted(task, agent, risk, noise, rng), {"kind": "scripted", "risk": risk, "noise": noise}
