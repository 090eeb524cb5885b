"""Scene plans of the embedded world: the drive, the camera timestamps and file names.

A plan is everything about a scene except its pixels: the world (geometry), the
ego's route and speed profile (it brakes to a stop at the first intersection, waits
a few seconds and drives off through the turn), the traffic, the 12 Hz camera
frames with their planar (nuScenes-style) and true ego poses, keyframes at 2 Hz,
and the nuScenes file names. A scene's time window ends just after the first turn,
so short windows see the turn and longer ones reach back into the stop (where
frames have zero baseline, as when a nuScenes car waits at a light).
"""
from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass

import numpy as np

from rubik_dataset.conventions import CAMERA_CHANNELS
from rubik_dataset.world import scene as W
from rubik_dataset.world import traffic as TR
from rubik_dataset.world.rig import RIG

BAD_WEATHER_EVERY = 3  # scene i with i % 3 == 2 is rainy or at night (exercises the weather filter)

# Scale of the terrain's bumps (m): the true camera heights, pitch and roll deviate from
# nuScenes' planar poses by about this much / 1-2 degrees.
TERRAIN_AMPLITUDE_M = 0.15

# The ego waits this far before the start of its first turn (for a gap in the traffic, like a
# nuScenes car at a light), with its rear axle 1.5 m short of the arc.
WAIT_BEFORE_TURN_M = 1.5


@dataclass(frozen=True)
class Drive:
    """Arc length along the route over time (t in s, 0 when the ego comes to rest): cruise at
    `speed`, brake at `decel` to rest at `s_stop`, wait `wait` s, accelerate at `accel` back
    to `speed`. Pure kinematics, vectorised."""

    s_stop: float
    speed: float
    decel: float
    accel: float
    wait: float

    def s(self, t) -> np.ndarray:
        t = np.asarray(t, float)
        v, tb, ta = self.speed, self.speed / self.decel, self.speed / self.accel
        before = np.where(t < -tb, self.s_stop - v * tb / 2 + v * (t + tb), self.s_stop - self.decel * t * t / 2)
        u = t - self.wait
        after = np.where(u < ta, self.s_stop + self.accel * u * u / 2, self.s_stop + v * ta / 2 + v * (u - ta))
        return np.where(t < 0, before, np.where(u < 0, self.s_stop, after))

    def time_at(self, s: float) -> float:
        """First time after the stop at which the ego reaches arc length s (> s_stop)."""
        v, ta = self.speed, self.speed / self.accel
        ds = s - self.s_stop
        if ds <= v * ta / 2:
            return self.wait + float(np.sqrt(2 * ds / self.accel))
        return self.wait + ta + (ds - v * ta / 2) / v


def stop_arc_length(world: W.World) -> float:
    """Where the ego comes to rest: just before its first turn."""
    return world.route.pieces[1][1] - WAIT_BEFORE_TURN_M


def make_drive(world: W.World, rng: np.random.Generator, speed: float | None = None) -> Drive:
    v = float(speed if speed is not None else rng.uniform(6.0, 9.0))
    return Drive(stop_arc_length(world), v, float(rng.uniform(2.0, 3.0)), float(rng.uniform(1.6, 2.4)),
                 float(rng.uniform(2.5, 5.0)))


@dataclass
class Frame:
    channel: str
    timestamp: int
    is_key_frame: bool
    sample_index: int           # the sample (keyframe) the frame belongs to
    world_from_ego_planar: np.ndarray
    world_from_ego_true: np.ndarray
    filename: str


@dataclass
class ScenePlan:
    index: int
    name: str
    world_seed: int
    weather: str
    description: str
    logfile: str
    date: str
    sample_times: list[int]
    frames: list[Frame]
    world: W.World
    drive: Drive
    t_first: float              # the first frame's time on the drive's clock (s; 0 = the ego comes to rest)

    def ego_true_at(self, time_us: int) -> np.ndarray:
        """world_from_ego_true (4×4) at any time (e.g. inside a frame's exposure, for motion blur)."""
        s = self.drive.s(np.array([self.t_first + (int(time_us) - self.sample_times[0]) / 1e6]))
        xy, yaw = self.world.route.pose(s)
        return W.ego_on_terrain(self.world.terrain, xy, yaw)[0]


def _weather(i: int) -> str:
    if i % BAD_WEATHER_EVERY != BAD_WEATHER_EVERY - 1:
        return "clear"
    return "rain" if (i // BAD_WEATHER_EVERY) % 2 == 0 else "night"


def plan_scene(i: int, seed: int, duration: float, fps: int, keyframe_hz: float,
               weather: str | None = None, speed: float | None = None,
               terrain_amplitude: float = TERRAIN_AMPLITUDE_M) -> ScenePlan:
    """Trajectory, timestamps and file names of scene i (no rendering)."""
    world_seed = seed * 1000 + i
    weather = weather or _weather(i)
    world = W.make_world(world_seed, terrain_amplitude=terrain_amplitude, weather=weather)
    rng = np.random.default_rng(np.random.SeedSequence([world_seed, 0x74726A]))
    drive = make_drive(world, rng, speed)
    if fps % keyframe_hz:
        raise ValueError(f"fps={fps} must be a multiple of keyframe_hz={keyframe_hz}")
    step = int(round(fps / keyframe_hz))
    n_frames = int(round(duration * fps)) + 1
    # the window ends 0.25 s after the first turn (the frames' times relative to the stop)
    arc = world.route.pieces[1]
    t_end = drive.time_at(arc[1] + arc[2]) + 0.25
    t_first = t_end - (n_frames - 1) / fps
    s_first, s_last = (float(x) for x in drive.s(np.array([t_first, t_end + 0.05])))
    if s_first < 0.0 or s_last > world.route.length - 1.0:
        raise ValueError(f"duration={duration} s needs {s_last - s_first:.0f} m of the route of scene {i} "
                         f"before and through its first turn, which has {world.route.length:.0f} m in all; "
                         "use a shorter --duration")
    # Level the ground under the frames this scene drives: zero mean ego height and zero
    # mean pitch/roll, so that the planar ego poses are unbiased over the scene.
    s_all = drive.s(t_first + np.arange(n_frames) / fps)
    world = W.make_world(world_seed, terrain_amplitude=terrain_amplitude, weather=weather,
                         level_poses=world.route.pose(s_all))
    t0 = 1534567890000000 + (seed * 97 + i) * 3_600_000_000  # µs; scenes one hour apart
    when = _dt.datetime.fromtimestamp(t0 / 1e6, tz=_dt.timezone.utc)
    logfile = f"n000-{when:%Y-%m-%d-%H-%M-%S}+0000"
    frame_us = [int(round(k * 1e6 / fps)) for k in range(n_frames)]
    sample_times = [t0 + frame_us[k] for k in range(0, n_frames, step)]
    frames = []
    for ch in CAMERA_CHANNELS:
        offset = RIG[ch][6]
        ts = np.array([t0 + frame_us[k] + offset for k in range(n_frames)])
        s = drive.s(t_first + (ts - t0) / 1e6)
        xy, yaw = world.route.pose(s)
        planar = W.planar_ego(xy, yaw)
        true = W.ego_on_terrain(world.terrain, xy, yaw)
        for k in range(n_frames):
            key = k % step == 0
            folder = "samples" if key else "sweeps"
            frames.append(Frame(ch, int(ts[k]), key, int(round(k / step)) if not key else k // step,
                                planar[k], true[k], f"{folder}/{ch}/{logfile}__{ch}__{int(ts[k])}.jpg"))
    for f in frames:  # sweeps after the last keyframe belong to the last sample
        f.sample_index = min(f.sample_index, len(sample_times) - 1)
    frames.sort(key=lambda f: (f.timestamp, f.channel))
    # traffic, checked against the ego's path at 20 Hz over the window (plus the rig's trigger spread)
    t_check = np.arange(0.0, (n_frames - 1) / fps + 0.1, 0.05)
    xy, yaw = world.route.pose(drive.s(t_first + t_check))
    world.traffic = TR.make_traffic(world, np.random.default_rng(np.random.SeedSequence([world_seed, 0x6D6F76])),
                                    xy, yaw, t_check, t0)
    turn = world.route.pieces[1][-1]
    parts = {"rain": ["Rain"], "night": ["Night"], "overcast": ["Overcast"]}.get(weather, [])
    parts += ["parked cars", "moving traffic"] + (["wait at intersection"] if t_first < drive.wait else [])
    parts += [f"turn {'left' if turn > 0 else 'right'} at intersection", "buildings", "trees", "street lights"]
    description = ", ".join(parts)
    description = description[0].upper() + description[1:]
    return ScenePlan(i, f"synth-{i:04d}", world_seed, weather, description, logfile, f"{when:%Y-%m-%d}",
                     sample_times, frames, world, drive, t_first)
