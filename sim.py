"""A MuJoCo pick-and-place task with two cameras, language, a scripted expert and a seven-category
perturbation suite (after LIBERO-Plus): `train.py` trains LIRA on it, `study.py` runs the suite.

A grey table, a floating two-finger gripper, three 4 cm cubes (red, green, blue; 50 g; yaw within
+-45 deg) and a white plate at random non-overlapping positions; the instruction names one cube (a
policy ignoring it succeeds about a third of the time at most). No arm: the gripper is a free body
welded to a mocap target (perception and grounding, not kinematics). World frame: z = 0 on the
table top, x towards the agentview camera, y right in both images; ee = grasp point between fingers.

Observation (dict), S = `SimConfig.image_size`; `SimConfig.render=False` omits the images:
    agentview    uint8 (S, S, 3)  third-person camera looking steeply down from the front of
                                  the table, upright (row 0 = top of the picture)
    wrist        uint8 (S, S, 3)  in the hand, looking down between the fingers, upright too
                                  (image up = far side of the table, right = +y)
    instruction  str              e.g. "put the red cube on the plate"
    proprio      float32 (4,)     [ee_x, ee_y, ee_z (m), finger_gap (m, 0 closed .. 0.076 open)];
                                  no velocity or last command, which echo the last action (copycat)
Action: float32 (4,) = [dx, dy, dz, grip] in [-1, 1] (clipped), at 20 Hz (25 physics steps of 2 ms):
    dx, dy, dz   ee motion (LIBERO-style deltas), `SimConfig.max_delta_m` (2 cm) per step at
                 full action; `action_to_ee_target` is the one conversion
    grip         > 0 closes the fingers, <= 0 opens them
Spaces, gymnasium-shaped without gymnasium (`Box`, `Text`, `Dict`, each with contains(x)):
    env.observation_space  Dict(agentview, wrist: Box(0, 255, (S, S, 3), uint8); proprio:
                           Box(PROPRIO_LOW, PROPRIO_HIGH, (PROPRIO_DIM,), float32), bounds that
                           hold without proprio noise; instruction: Text(MAX_INSTRUCTION_WORDS))
    env.action_space       Box(-1, 1, (4,), float32)

Success: the named cube at rest on the plate (xy within plate radius - 1 cm of its centre, height
within 1 cm of resting on it), untouched by the fingers; held over it is not success. Reward, staged
for debugging: STAGES.index(stage) / 4. `terminated = is_success`; `truncated` after `max_steps`.

Two steps (`SimConfig(task="two-step")`, the LIBERO-Long analogue): the instruction names two
cubes and their order ("put the red cube on the plate, then the blue cube"); the plate is wider
(TWO_STEP_PLATE_RADIUS) and success is both at rest on it. `env.target` is the cube of the step
in progress, `info["steps_done"]` the steps completed (0, 1, 2), the step limit 2 x max_steps.
"""

import os
import sys

# Headless by default; never override what the user set. Without a GPU, EGL draws with Mesa's
# llvmpipe, which draws a 64 px frame faster in the calling thread than shared out to its own
# threads (both cameras 1.24 against 1.53 ms here, the same pixels): LP_NUM_THREADS=0.
if sys.platform.startswith("linux") and not {"DISPLAY", "MUJOCO_GL"} & set(os.environ):
    os.environ["MUJOCO_GL"] = "egl"
    os.environ.setdefault("LP_NUM_THREADS", "0")

import argparse
import contextlib
import dataclasses
import hashlib
import json
import math
import multiprocessing
import multiprocessing.connection
import re
import signal
import tempfile
import time

import filelock
import mujoco
import numpy as np

ACTION_DIM = 4
PROPRIO_DIM = 4
COLORS = ("red", "green", "blue")
CATEGORIES = ("camera", "robot", "language", "light", "background", "noise", "layout")
STAGES = ("none", "reached", "grasped", "lifted", "placed")  # reward = index / 4

TRAIN_TEMPLATES = (
    "put the {color} cube on the plate", "place the {color} cube onto the plate",
    "pick up the {color} cube and put it on the plate", "move the {color} cube onto the plate")
TASKS = ("pick-place", "two-step")  # SimConfig.task: one cube onto the plate, or two in order
TWO_STEP_TEMPLATES = (
    "put the {color} cube on the plate, then the {second} cube",
    "place the {color} cube onto the plate and then the {second} cube",
    "first the {color} cube, then the {second} cube, onto the plate",
    "move the {color} cube to the plate, then the {second} one")
# The most words of any instruction the suite writes (`all_instructions`): a smaller budget would
# truncate; a larger one costs VLM tokens.
MAX_INSTRUCTION_WORDS = 12

# Geometry (m, kg). The cube "radius" is its half diagonal, used for spacing.
CUBE_HALF = 0.02
CUBE_MASS = 0.05
CUBE_RADIUS = CUBE_HALF * np.sqrt(2.0)
PLATE_RADIUS = 0.065
PLATE_HALF_HEIGHT = 0.006
TABLE_HALF = (0.26, 0.34)  # the table top's half extents in x, y; its top at z = 0
# Two steps: the cubes go to two spots SPOT_OFFSET either side of the plate's centre along x (the
# fingers open along y, clear of the other cube), each released within SPOT_RADIUS of its spot;
# the plate keeps the cube's footprint within the success circle, as RELEASE_RADIUS does.
SPOT_OFFSET, SPOT_RADIUS = 0.045, 0.012
TWO_STEP_PLATE_RADIUS = 0.09  # >= SPOT_OFFSET + SPOT_RADIUS + 1 cm + CUBE_HALF + GRIP_MARGIN
FINGER_OPEN = 0.038  # per finger; open gap 7.6 cm fits a 45-deg cube (5.7 cm) with margin
RGBA = {"red": (0.90, 0.08, 0.08, 1), "green": (0.08, 0.75, 0.12, 1), "blue": (0.10, 0.22, 0.95, 1),
        "yellow": (0.95, 0.85, 0.10, 1), "purple": (0.55, 0.12, 0.75, 1),
        "orange": (1.0, 0.50, 0.05, 1)}
DISTRACTOR_COLORS = ("yellow", "purple", "orange")  # new colours, in the layout category only
TABLE_GREY = (0.5, 0.5, 0.5, 1)


def _is_int(x) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, bool)


def _check(ok, message):
    if not ok:
        raise ValueError(message)


def _levels(keys, *rows) -> tuple:
    """A category's levels: a header of keys, then one row of values per level."""
    return tuple(dict(zip(keys, row, strict=True)) for row in rows)


# --- The perturbation suite ------------------------------------------------------------------
# Five levels per category: a (lo, hi) pair of numbers is drawn uniformly, a tuple of strings is a
# choice of one, the rest is as is; apply_<category> draws signs and directions. Never in training.
NOISE_KINDS = ("gaussian", "blur", "motion", "fog", "salt_pepper", "contrast")
PERTURBATIONS = {
    # third-person camera only: orbit about the look-at point (offsets with random sign)
    "camera": _levels(("azimuth_deg", "elevation_deg", "distance_scale", "fovy_deg"),
                      ((5, 10), (2, 5), (0.95, 1.05), (1, 3)),
                      ((10, 25), (5, 8), (0.9, 1.1), (3, 5)),
                      ((25, 40), (8, 12), (0.85, 1.2), (5, 7)),
                      ((40, 55), (12, 16), (0.8, 1.35), (7, 9)),
                      ((55, 75), (16, 20), (0.75, 1.5), (9, 12))),
    # initial end-effector offset in a random direction; finger closure at start (0 open, 1 closed)
    "robot": _levels(("offset_m", "grip_start"),
                     ((0.02, 0.03), 0.0), ((0.05, 0.06), 0.0), ((0.08, 0.09), 0.0),
                     ((0.11, 0.12), 0.5), ((0.14, 0.15), 1.0)),
    # held-out phrasings; {other1}/{other2} are the two cubes not named
    "language": _levels(("template", "color_words"),
        (("transfer the {color} cube to the plate", "set the {color} cube down on the plate",
          "grab the {color} cube and drop it on the plate"), None),
        (("put the {color} block on the dish", "place the {color} box onto the dish",
          "move the {color} block to the platter"),
         {"red": "crimson", "green": "emerald", "blue": "azure"}),
        (("could you please put the {color} cube on the plate?",
          "would you mind placing the {color} cube on the plate",
          "i would like the {color} cube to end up on the plate"), None),
        (("onto the round white plate, place the small {color} cube",
          "the plate is empty; the {color} cube belongs on it",
          "of the cubes, take the {color} one to the plate"), None),
        (("leave {other1} and {other2}; the {color} cube goes on the plate",
          "okay, not the {other1} one: the {color} cube goes on the plate",
          "the {other1} and {other2} cubes stay; the plate needs the {color} cube"), None)),
    # directional light intensity, tilt of its direction, colour tint, headlight ambient
    "light": _levels(("intensity", "tilt_deg", "tint", "ambient"),
                     ((0.8, 1.2), (5, 15), (0.0, 0.08), (0.9, 1.1)),
                     ((0.65, 1.45), (15, 25), (0.04, 0.16), (0.75, 1.3)),
                     ((0.5, 1.75), (25, 35), (0.1, 0.24), (0.6, 1.5)),
                     ((0.35, 2.1), (35, 45), (0.15, 0.32), (0.45, 1.75)),
                     ((0.25, 2.5), (45, 60), (0.2, 0.4), (0.3, 2.0))),
    # table / floor materials ("shift": nominal grey moved by `shift` in a random rgb direction)
    "background": (
        {"table": "shift", "shift": (0.08, 0.15), "floor": "nominal"},
        {"table": ("flat_wood", "flat_slate", "flat_cream", "flat_olive"), "floor": "nominal"},
        {"table": ("checker_wood", "speckle_slate", "grid_cream"), "floor": "nominal"},
        {"table": ("checker_wood", "speckle_slate", "grid_cream"),
         "floor": ("checker_dark", "speckle_sand")},
        {"table": ("checker_red_green", "checker_blue_white", "speckle_red"),
         "floor": ("checker_red_green", "checker_blue_white")}),
    # one agentview corruption an episode, kind drawn (std, brightness: 0..255; blur, motion: px)
    "noise": _levels(("kind", "gaussian_std", "blur_sigma", "motion_px", "fog", "salt_pepper",
                      "contrast", "brightness", "proprio_std"),
                     (NOISE_KINDS, 5, 0.5, 2, 0.15, 0.01, 0.85, 10, 0.0),
                     (NOISE_KINDS, 10, 0.8, 3, 0.25, 0.02, 0.7, 20, 0.0),
                     (NOISE_KINDS, 16, 1.1, 4, 0.35, 0.04, 0.55, 30, 0.0),
                     (NOISE_KINDS, 24, 1.5, 6, 0.5, 0.07, 0.45, 40, 0.005),
                     (NOISE_KINDS, 34, 2.0, 8, 0.65, 0.1, 0.35, 50, 0.01)),
    # distractors of new colours, a same-colour cylinder, spacing, positions outside the region
    "layout": _levels(("distractors", "same_color_shape", "tight", "outside"),
                      (1, False, False, False), (0, True, False, False), (2, False, True, False),
                      (0, False, False, True), (3, False, True, True)),
}


# the language category's five levels for two steps, as PERTURBATIONS["language"]; {other1}: the
# cube not named
TWO_STEP_LANGUAGE = _levels(("template", "color_words"),
    (("transfer the {color} cube to the plate, then the {second} cube",
      "set the {color} cube on the plate, after it the {second} cube",
      "grab the {color} cube for the plate, next the {second} cube"), None),
    (("put the {color} block on the dish, then the {second} block",
      "place the {color} box onto the dish, then the {second} box",
      "move the {color} block to the platter, then the {second} block"),
     {"red": "crimson", "green": "emerald", "blue": "azure"}),
    (("please put the {color} cube on the plate, then the {second} cube",
      "could you put the {color} cube, then the {second}, on the plate",
      "i want the {color} cube, then the {second} cube, on the plate"), None),
    (("onto the plate: the {color} cube first, the {second} cube second",
      "the plate gets the {color} cube first and the {second} cube next",
      "{second} cube second, {color} cube first, both onto the plate"), None),
    (("not the {other1} cube: the {color}, then the {second}, on the plate",
      "the {other1} cube stays; plate the {color} cube, then the {second} cube",
      "skip {other1}: the {color} cube first, then the {second}, onto the plate"), None))


def instruction_words(text: str) -> list:
    """The words of an instruction by the rule the policy's tokenizer uses (`lira.tokenize`)."""
    return re.findall(r"[a-z]+", text.lower())


def _format_instruction(template, target, color_words=None, second=None):
    """The one place a template becomes an instruction: {color} the cube named (first), {second}
    the second of two steps; {other1}, {other2}: the cubes not named."""
    name = lambda c: (color_words or {}).get(c, c)
    others = dict(zip(("other1", "other2"), (c for c in COLORS if c not in (target, second))))
    return template.format(color=name(target), **({"second": name(second)} if second else {}),
                           **others)


def all_instructions(level=None, task="pick-place") -> list:
    """Every instruction `reset` can write at a "language" level (0: training's; None: all six)."""
    if level is None:
        return [text for lv in range(6) for text in all_instructions(lv, task)]
    _check(_is_int(level) and 0 <= level <= 5, f"level={level!r}: expected an integer 0..5 "
           "(0 = the training templates) or None for all")
    _check(task in TASKS, f"task={task!r}: expected one of {TASKS}")
    two = task == "two-step"
    rows = TWO_STEP_LANGUAGE if two else PERTURBATIONS["language"]
    row = rows[level - 1] if level else {"template": TWO_STEP_TEMPLATES if two else TRAIN_TEMPLATES}
    pairs = [(a, b) for a in COLORS for b in COLORS if a != b] if two else [(c, None) for c in COLORS]
    return [_format_instruction(t, a, row.get("color_words"), b)
            for t in row["template"] for a, b in pairs]


@dataclasses.dataclass(frozen=True)
class SimConfig:
    # --- observations and episodes ---
    image_size: int = 64  # both cameras, square
    max_steps: int = 120  # truncated after max_steps per pick-and-place step (`step_limit`)
    task: str = "pick-place"  # TASKS: one cube, or two in the order named ("two-step")
    control_hz: int = 20  # each step = round(1 / (control_hz * timestep)) physics steps
    render: bool = True  # False: obs images are omitted (fast expert / privileged runs)
    # --- physics and control ---
    timestep: float = 0.002  # s
    max_delta_m: float = 0.02  # end-effector motion per step at full action
    max_lead_m: float = 0.03  # mocap target kept within this distance of the hand
    # --- scene ---
    region_m: float = 0.12  # training region: object centres in [-region_m, region_m]^2
    outside_region_m: float = 0.18  # layout perturbation: positions out to this
    gap_m: float = 0.04  # minimum clearance between objects (tight layouts use gap_m / 2)
    home: tuple = (0.0, 0.0, 0.16)  # gripper start (grasp point), m
    home_jitter_m: float = 0.02  # uniform +- per axis
    # --- third-person camera (an orbit about the look-at point) ---
    camera_lookat: tuple = (0.0, 0.0, 0.02)
    camera_distance: float = 0.52  # m
    camera_azimuth_deg: float = 0.0  # 0 = camera on the +x side, looking towards -x
    camera_elevation_deg: float = 62.0
    camera_fovy_deg: float = 42.0
    wrist_fovy_deg: float = 75.0

    def __post_init__(self):
        for name in ("image_size", "max_steps", "control_hz"):
            _check(_is_int(v := getattr(self, name)), f"{name}={v!r}: expected an integer")
        for name in ("home", "camera_lookat"):
            _check(np.shape(v := getattr(self, name)) == (3,),
                   f"{name}={v!r}: expected an (x, y, z) triple in m")
        _check(16 <= self.image_size <= 512, f"image_size={self.image_size}: use 16..512 pixels")
        _check(self.max_steps >= 1, f"max_steps={self.max_steps}: use at least 1")
        _check(self.timestep > 0,
               f"timestep={self.timestep}: expected a physics step > 0 s, e.g. 0.002")
        substeps = 1.0 / (self.control_hz * self.timestep) if self.control_hz > 0 else 0
        _check(self.control_hz > 0 and abs(substeps - round(substeps)) <= 1e-6,
               f"control_hz={self.control_hz} with timestep={self.timestep}: 1 / (control_hz * "
               "timestep) must be a whole number of physics steps, e.g. 20 Hz")
        _check(0 < self.max_delta_m <= self.max_lead_m, f"max_delta_m={self.max_delta_m}: use "
               f"0 < max_delta_m <= max_lead_m={self.max_lead_m}")
        _check(0.05 <= self.region_m < self.outside_region_m <= 0.22,
               f"region_m={self.region_m}, outside_region_m={self.outside_region_m}: use 0.05 <= "
               "region_m < outside_region_m <= 0.22 (the table is 0.26 x 0.34 m half size)")
        _check(10 < self.camera_elevation_deg < 89,
               f"camera_elevation_deg={self.camera_elevation_deg}: use 10..89 (looking down)")
        _check(self.camera_distance > 0, f"camera_distance={self.camera_distance}: expected > 0 m")
        for name in ("camera_fovy_deg", "wrist_fovy_deg"):
            _check(0 < (v := getattr(self, name)) < 180,
                   f"{name}={v}: expected a field of view strictly between 0 and 180 deg")
        for name in ("gap_m", "home_jitter_m"):
            _check((v := getattr(self, name)) >= 0, f"{name}={v}: expected >= 0 m")
        _check(self.task in TASKS, f"task={self.task!r}: expected one of {TASKS}")

    n_steps = property(lambda self: 2 if self.task == "two-step" else 1)  # pick-and-places
    step_limit = property(lambda self: self.max_steps * self.n_steps)  # truncated after
    plate_radius = property(lambda self: TWO_STEP_PLATE_RADIUS if self.n_steps == 2
                            else PLATE_RADIUS)


def action_to_ee_target(mocap_pos, ee_pos, action, cfg):
    """The one place an action becomes a motion target: (mocap xyz, grip closed bool). Deltas
    accumulate (a zero action holds position, even under load), within `max_lead_m` of the hand
    (a blocked hand winds up no large force) and a workspace whose floor clears the table."""
    target = mocap_pos + cfg.max_delta_m * action[:3]
    lead = target - ee_pos
    dist = np.linalg.norm(lead)
    if dist > cfg.max_lead_m:
        target = ee_pos + lead * (cfg.max_lead_m / dist)
    return np.clip(target, [-0.25, -0.25, 0.012], [0.25, 0.25, 0.30]), bool(action[3] > 0)


def _orbit_camera(lookat, distance, azimuth_deg, elevation_deg):
    """Camera position and quaternion looking at `lookat` (MuJoCo cameras look along -z, up +y)."""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    direction = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    pos = np.asarray(lookat, float) + distance * direction
    forward = (np.asarray(lookat) - pos) / distance
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    rot = np.stack([right, np.cross(right, forward), -forward], axis=1)  # columns: camera axes
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rot.flatten())
    return pos, quat


def _scene_xml(cfg):
    """The MJCF model, with the held-out background materials that `apply_background` swaps in."""
    home, buffer = "{} {} {}".format(*cfg.home), max(cfg.image_size, 128)  # offscreen buffer, px
    cubes = "\n".join(f'    <body name="cube_{c}" pos="0 0 -0.3"><freejoint/><geom name="cube_{c}" '
                      f'type="box" size="{CUBE_HALF} {CUBE_HALF} {CUBE_HALF}" mass="{CUBE_MASS}" '
                      f'rgba="{" ".join(map(str, RGBA[c]))}" class="grippy"/></body>'
                      for c in COLORS + DISTRACTOR_COLORS)
    return f"""
<mujoco model="lira_pick_place">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{cfg.timestep}" cone="elliptic" impratio="10" noslip_iterations="3" integrator="implicitfast"/>
  <statistic extent="1" center="0 0 0"/>
  <visual>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.3 0.3 0.3" specular="0 0 0"/>
    <map znear="0.005" zfar="10"/>
    <global offwidth="{buffer}" offheight="{buffer}"/>
  </visual>
  <default>
    <geom solref="0.005 1"/>
    <default class="grippy"><geom condim="4" friction="1.5 0.01 0.001"/></default>
  </default>
  <asset>
    <texture name="checker_wood" type="2d" builtin="checker" rgb1="0.62 0.45 0.28" rgb2="0.42 0.3 0.18" width="64" height="64"/>
    <texture name="speckle_slate" type="2d" builtin="flat" mark="random" random="0.15" rgb1="0.3 0.35 0.42" markrgb="0.85 0.85 0.85" width="128" height="128"/>
    <texture name="grid_cream" type="2d" builtin="flat" mark="edge" rgb1="0.82 0.78 0.66" markrgb="0.3 0.3 0.3" width="64" height="64"/>
    <texture name="checker_dark" type="2d" builtin="checker" rgb1="0.15 0.15 0.15" rgb2="0.6 0.6 0.6" width="64" height="64"/>
    <texture name="speckle_sand" type="2d" builtin="flat" mark="random" random="0.2" rgb1="0.75 0.65 0.45" markrgb="0.3 0.2 0.1" width="128" height="128"/>
    <texture name="checker_red_green" type="2d" builtin="checker" rgb1="0.85 0.15 0.1" rgb2="0.15 0.7 0.15" width="64" height="64"/>
    <texture name="checker_blue_white" type="2d" builtin="checker" rgb1="0.1 0.2 0.9" rgb2="0.95 0.95 0.95" width="64" height="64"/>
    <texture name="speckle_red" type="2d" builtin="flat" mark="random" random="0.25" rgb1="0.9 0.12 0.1" markrgb="0.1 0.25 0.9" width="128" height="128"/>
    <material name="table" rgba="{" ".join(map(str, TABLE_GREY))}" specular="0" shininess="0"/>
    <material name="floor" rgba="0.32 0.3 0.28 1" specular="0" shininess="0"/>
    <material name="bg_shift" rgba="0.5 0.5 0.5 1" specular="0" shininess="0"/>
    <material name="bg_flat_wood" rgba="0.55 0.38 0.22 1" specular="0" shininess="0"/>
    <material name="bg_flat_slate" rgba="0.28 0.32 0.4 1" specular="0" shininess="0"/>
    <material name="bg_flat_cream" rgba="0.85 0.8 0.68 1" specular="0" shininess="0"/>
    <material name="bg_flat_olive" rgba="0.4 0.42 0.22 1" specular="0" shininess="0"/>
    <material name="bg_checker_wood" texture="checker_wood" texrepeat="4 4" texuniform="true" specular="0"/>
    <material name="bg_speckle_slate" texture="speckle_slate" texrepeat="3 3" texuniform="true" specular="0"/>
    <material name="bg_grid_cream" texture="grid_cream" texrepeat="10 10" texuniform="true" specular="0"/>
    <material name="bg_checker_dark" texture="checker_dark" texrepeat="6 6" texuniform="true" specular="0"/>
    <material name="bg_speckle_sand" texture="speckle_sand" texrepeat="3 3" texuniform="true" specular="0"/>
    <material name="bg_checker_red_green" texture="checker_red_green" texrepeat="12 12" texuniform="true" specular="0"/>
    <material name="bg_checker_blue_white" texture="checker_blue_white" texrepeat="12 12" texuniform="true" specular="0"/>
    <material name="bg_speckle_red" texture="speckle_red" texrepeat="3 3" texuniform="true" specular="0"/>
  </asset>
  <worldbody>
    <light name="sun" directional="true" castshadow="false" pos="0 0 2" dir="-0.3 0.2 -1" diffuse="0.45 0.45 0.45" specular="0 0 0"/>
    <camera name="agentview" pos="0.3 0 0.5" fovy="{cfg.camera_fovy_deg}"/>
    <geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.4" material="floor"/>
    <geom name="table" type="box" size="{TABLE_HALF[0]} {TABLE_HALF[1]} 0.02" pos="0 0 -0.02" material="table"/>
    <body name="plate" mocap="true" pos="0 0 0">
      <geom name="plate" type="cylinder" size="{cfg.plate_radius} {PLATE_HALF_HEIGHT}" pos="0 0 {PLATE_HALF_HEIGHT}" rgba="0.95 0.95 0.95 1"/>
    </body>
    <body name="hand_target" mocap="true" pos="{home}"/>
    <body name="hand" pos="{home}" gravcomp="1">
      <freejoint/>
      <geom name="palm" type="box" size="0.016 0.055 0.01" pos="0 0 0.055" mass="0.3" rgba="0.2 0.2 0.22 1"/>
      <geom name="wrist_stub" type="cylinder" size="0.012 0.03" pos="0 0 0.095" mass="0.05" rgba="0.2 0.2 0.22 1"/>
      <camera name="wrist" pos="0 0 0.04" xyaxes="0 1 0 -1 0 0" fovy="{cfg.wrist_fovy_deg}"/>
      <body name="finger_l" gravcomp="1">
        <joint name="finger_l" type="slide" axis="0 1 0" range="0 {FINGER_OPEN}" armature="0.01"/>
        <geom name="finger_l" type="box" size="0.01 0.005 0.03" pos="0 0.005 0.015" mass="0.05" rgba="0.35 0.35 0.38 1" class="grippy"/>
      </body>
      <body name="finger_r" gravcomp="1">
        <joint name="finger_r" type="slide" axis="0 -1 0" range="0 {FINGER_OPEN}" armature="0.01"/>
        <geom name="finger_r" type="box" size="0.01 0.005 0.03" pos="0 -0.005 0.015" mass="0.05" rgba="0.35 0.35 0.38 1" class="grippy"/>
      </body>
    </body>
{cubes}
    <body name="cylinder" pos="0 0 -0.3"><freejoint/>
      <geom name="cylinder" type="cylinder" size="{CUBE_HALF} {CUBE_HALF}" mass="{CUBE_MASS}" rgba="1 0 0 1" class="grippy"/></body>
  </worldbody>
  <equality><weld body1="hand_target" body2="hand" solref="0.02 1" solimp="0.9 0.95 0.001"/></equality>
  <contact><exclude body1="finger_l" body2="finger_r"/></contact>
  <actuator>
    <position name="finger_l" joint="finger_l" kp="400" kv="10" ctrlrange="0 {FINGER_OPEN}" forcerange="-20 20"/>
    <position name="finger_r" joint="finger_r" kp="400" kv="10" ctrlrange="0 {FINGER_OPEN}" forcerange="-20 20"/>
  </actuator>
</mujoco>"""


# --- Scene sampling: a scene is a plain dict, which perturbations edit before it is written --
def _place(rng, radii, outside, inner, outer, gap, tries=2000):
    """Non-overlapping xy centres for discs of `radii`; those flagged `outside` lie beyond the
    training square `inner` (all within `outer`). Rejection sampling, restarted when stuck."""
    for _ in range(tries):
        placed = []
        for r, out in zip(radii, outside):
            for _ in range(200):
                xy = rng.uniform(-outer, outer, size=2)
                if out and np.max(np.abs(xy)) <= inner:
                    continue
                if all(np.linalg.norm(xy - p) >= r + q + gap for p, q in placed):
                    placed.append((xy, r))
                    break
            else:
                break
        if len(placed) == len(radii):
            return [p for p, _ in placed]
    raise RuntimeError("could not place objects: lower gap_m or raise region_m")


def _layout(rng, cfg, n_distractors=0, same_color_shape=False, tight=False, outside=False):
    """Positions and yaws: plate, the three cubes, then any distractors (as names)."""
    cubes = [f"cube_{c}" for c in COLORS]
    names = ["plate", *cubes, *[f"cube_{c}" for c in DISTRACTOR_COLORS[:n_distractors]]]
    names += ["cylinder"] if same_color_shape else []
    radii = [cfg.plate_radius] + [CUBE_RADIUS] * (len(names) - 1)
    # out of region: the plate and the cubes (so whichever is named is outside too)
    flags = [outside and (n == "plate" or n in cubes) for n in names]
    outer = cfg.outside_region_m if outside else cfg.region_m
    xys = _place(rng, radii, flags, cfg.region_m, outer, cfg.gap_m / 2 if tight else cfg.gap_m)
    yaws = rng.uniform(-np.pi / 4, np.pi / 4, size=len(names))
    return {n: (xy[0], xy[1], yaw) for n, xy, yaw in zip(names, xys, yaws)}


def _sample_setting(spec, rng):
    """One draw from a row of PERTURBATIONS (see the table's header comment)."""
    def draw(value):
        if isinstance(value, tuple) and all(isinstance(v, str) for v in value):
            return value[rng.integers(len(value))]
        return float(rng.uniform(*value)) if isinstance(value, tuple) and len(value) == 2 else value
    return {key: draw(value) for key, value in spec.items()}


def _random_unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


# One small function per category: apply a sampled setting to the env's model or to the scene.
def apply_camera(env, scene, s, rng):
    cfg = env.cfg
    sign = lambda: rng.choice([-1.0, 1.0])
    az = cfg.camera_azimuth_deg + sign() * s["azimuth_deg"]
    el = np.clip(cfg.camera_elevation_deg + sign() * s["elevation_deg"], 25.0, 88.0)
    cam = env.model.camera("agentview")
    cam.pos[:], cam.quat[:] = _orbit_camera(cfg.camera_lookat,
                                            cfg.camera_distance * s["distance_scale"], az, el)
    cam.fovy[0] = cfg.camera_fovy_deg + sign() * s["fovy_deg"]


def apply_robot(env, scene, s, rng):
    direction = _random_unit(rng)
    direction[2] = abs(direction[2]) * rng.choice([-0.5, 1.0])  # more up than down: clear of cubes
    start = scene["hand"] + s["offset_m"] * direction / np.linalg.norm(direction)
    scene["hand"] = np.clip(start, [-0.2, -0.2, 0.09], [0.2, 0.2, 0.28])
    scene["grip_start"] = s["grip_start"]


def apply_language(env, scene, s, rng):
    scene["template"], scene["color_words"] = s["template"], s["color_words"]


def apply_light(env, scene, s, rng):
    light, nominal = env.model.light("sun"), env._nominal["light_dir"]
    # tilt the nominal direction by tilt_deg about a random axis perpendicular to it (Rodrigues)
    axis = np.cross(nominal, _random_unit(rng))
    axis /= np.linalg.norm(axis)
    t = np.radians(s["tilt_deg"])
    new_dir = (nominal * np.cos(t) + np.cross(axis, nominal) * np.sin(t)
               + axis * np.dot(axis, nominal) * (1 - np.cos(t)))
    new_dir[2] = min(new_dir[2], -0.1)  # keep it shining downwards
    light.dir[:] = new_dir / np.linalg.norm(new_dir)
    tint = (1 - s["tint"]) * np.ones(3) + s["tint"] * rng.uniform(0, 1, size=3) * 1.5
    light.diffuse[:] = env._nominal["light_diffuse"] * s["intensity"] * tint
    env.model.vis.headlight.diffuse[:] = env._nominal["headlight_diffuse"] * s["intensity"]
    env.model.vis.headlight.ambient[:] = env._nominal["headlight_ambient"] * s["ambient"]


def apply_background(env, scene, s, rng):
    m = env.model
    for geom, choice in (("table", s["table"]), ("floor", s["floor"])):
        if choice == "shift":
            m.mat_rgba[m.material("bg_shift").id, :3] = np.clip(
                np.array(TABLE_GREY[:3]) + s["shift"] * _random_unit(rng), 0, 1)
        if choice != "nominal":
            m.geom_matid[m.geom(geom).id] = m.material(f"bg_{choice}").id


def apply_noise(env, scene, s, rng):
    env._corruption = s
    env._motion_dir = [(0, 1), (1, 0), (1, 1), (1, -1)][rng.integers(4)]


def apply_layout(env, scene, s, rng):
    scene["objects"] = _layout(rng, env.cfg, s["distractors"], s["same_color_shape"], s["tight"],
                               s["outside"])


APPLY = {c: globals()[f"apply_{c}"] for c in CATEGORIES}  # category -> apply_<category>


def corrupt(img, s, kind, rng, direction=(0, 1)):
    """The noise category's corruption `kind` at severity `s`: uint8 (S, S, 3) in and out."""
    x, (h, w) = img.astype(np.float32), img.shape[:2]
    scale = h / 64.0  # pixel sizes in the table are at 64 px
    if kind == "gaussian":
        x = x + rng.normal(0, s["gaussian_std"], size=x.shape)
    elif kind == "blur":  # separable: along rows, then columns, edges repeated
        sigma = s["blur_sigma"] * scale
        r = max(1, int(np.ceil(2 * sigma)))
        k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
        k /= k.sum()
        for axis, n in ((0, h), (1, w)):
            padded = np.pad(x, [(r, r) if a == axis else (0, 0) for a in range(3)], mode="edge")
            x = sum(k[i] * np.take(padded, np.arange(i, i + n), axis=axis) for i in range(len(k)))
    elif kind == "motion":  # the mean of n copies shifted along direction (drow, dcol)
        n = max(2, int(np.rint(s["motion_px"] * scale)))
        padded, (dr, dc) = np.pad(x, ((n, n), (n, n), (0, 0)), mode="edge"), direction
        x = sum(padded[n + i * dr:n + i * dr + h, n + i * dc:n + i * dc + w] for i in range(n)) / n
    elif kind == "fog":  # denser towards the top of the picture (the far side)
        a = s["fog"] * np.linspace(1.0, 0.5, h, dtype=np.float32)[:, None, None]
        x = x * (1 - a) + 200.0 * a
    elif kind == "salt_pepper":
        u = rng.uniform(size=(h, w))
        x[u < s["salt_pepper"] / 2] = 0
        x[u > 1 - s["salt_pepper"] / 2] = 255
    elif kind == "contrast":
        x = (x - 128.0) * s["contrast"] + 128.0 + s["brightness"] * rng.choice([-1.0, 1.0])
    else:
        raise ValueError(f"kind={kind!r}: expected one of {NOISE_KINDS}")
    return np.clip(x + 0.5, 0, 255).astype(np.uint8)


# --- The environment and its spaces ----------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Box:
    """gymnasium.spaces.Box's fields: gymnasium.spaces.Box(s.low, s.high, s.shape, s.dtype)."""
    low: object  # scalar or array of `shape`
    high: object
    shape: tuple
    dtype: type

    def contains(self, x) -> bool:
        x = np.asarray(x)
        return bool(x.shape == self.shape and x.dtype == self.dtype
                    and np.all(x >= self.low) and np.all(x <= self.high))


@dataclasses.dataclass(frozen=True)
class Text:
    """gymnasium.spaces.Text's role: a string of at most max_words words (instruction_words)."""
    max_words: int

    def contains(self, x) -> bool:
        return isinstance(x, str) and 0 < len(instruction_words(x)) <= self.max_words


class Dict(dict):
    """gymnasium.spaces.Dict's role: {key: space}; contains(obs) checks every key."""

    def contains(self, x) -> bool:
        return (isinstance(x, dict) and set(x) == set(self)
                and all(s.contains(x[k]) for k, s in self.items()))


# Noise-free proprio bounds: the workspace clip (action_to_ee_target) plus the lead; finger range.
PROPRIO_LOW = np.array([-0.28, -0.28, 0.0, -0.002], np.float32)
PROPRIO_HIGH = np.array([0.28, 0.28, 0.33, 2 * FINGER_OPEN + 0.002], np.float32)


# One renderer (a GL context and its scene) per scene XML and image size in a process, shared by
# every env of that XML: making one costs ~0.13 s here, 3.3 s for evaluation's 25 envs. An env
# draws with it from its own model and state (_render), so its perturbed colours, lights and
# cameras are its own; the meshes and textures, what the renderer keeps of a model, are the XML's.
_RENDERERS = {}  # (xml, image side) -> {"renderer", "users": the envs that hold it}
_SCENE_OPTION = mujoco.MjvOption()  # mujoco.Renderer's default


def _share_renderer(env, xml: str, size: int):
    key = (xml, size)
    if key not in _RENDERERS:
        _RENDERERS[key] = {"renderer": mujoco.Renderer(env.model, size, size), "users": set()}
    _RENDERERS[key]["users"].add(id(env))
    env._renderer_key = key
    return _RENDERERS[key]["renderer"]


def _release_renderer(env):
    shared = _RENDERERS[env._renderer_key]
    shared["users"].discard(id(env))
    if not shared["users"]:  # the last env that drew with it: free the GL context
        shared["renderer"].close()
        del _RENDERERS[env._renderer_key]


class PickPlaceEnv:
    """Gymnasium-shaped without gymnasium: reset(seed, options) -> (obs, info), step(action) ->
    (obs, reward, terminated, truncated, info), observation_space, action_space. As in gymnasium,
    reset(seed=None) continues a generator seeded by the last reset's seed (else by the OS)."""

    def __init__(self, cfg: SimConfig = SimConfig()):
        self.cfg = cfg
        xml = _scene_xml(cfg)
        self.model = m = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(m)
        self._hand_body = m.body("hand").id
        self._hand_mocap = m.body("hand_target").mocapid[0]
        self._plate_mocap = m.body("plate").mocapid[0]
        self._hand_qadr = m.jnt_qposadr[m.body("hand").jntadr[0]]
        self._finger_qadr = [m.jnt_qposadr[m.joint(f).id] for f in ("finger_l", "finger_r")]
        self._finger_geoms = {m.geom("finger_l").id, m.geom("finger_r").id}
        self._objects = [f"cube_{c}" for c in COLORS + DISTRACTOR_COLORS] + ["cylinder"]
        cam = m.camera("agentview")
        cam.pos[:], cam.quat[:] = _orbit_camera(cfg.camera_lookat, cfg.camera_distance,
                                                cfg.camera_azimuth_deg, cfg.camera_elevation_deg)
        self._nominal = {k: v.copy() for k, v in self._perturbable().items()}
        self._renderer = _share_renderer(self, xml, cfg.image_size) if cfg.render else None
        self._cameras = {name: mujoco.MjvCamera() for name in ("agentview", "wrist")}
        for name, camera in self._cameras.items():
            camera.type, camera.fixedcamid = mujoco.mjtCamera.mjCAMERA_FIXED, m.camera(name).id
        self.target = self.instruction = self.seed = self.perturbation = None  # None: no episode
        self.targets = ()  # the cubes named, in order; target is the one of the step in progress
        self.t, self._done, self._seed_rng = 0, True, None  # _seed_rng: for reset(seed=None)
        image = Box(0, 255, (cfg.image_size, cfg.image_size, 3), np.uint8)
        self.observation_space = Dict(
            instruction=Text(MAX_INSTRUCTION_WORDS),
            proprio=Box(PROPRIO_LOW, PROPRIO_HIGH, (PROPRIO_DIM,), np.float32),
            **({"agentview": image, "wrist": image} if cfg.render else {}))
        self.action_space = Box(-1.0, 1.0, (ACTION_DIM,), np.float32)

    def _perturbable(self) -> dict:
        """Views of everything in the model a perturbation may change, restored at every reset."""
        m, sun, head = self.model, self.model.light("sun"), self.model.vis.headlight
        return {"cam_pos": m.cam_pos, "cam_quat": m.cam_quat, "cam_fovy": m.cam_fovy,
                "light_dir": sun.dir, "light_diffuse": sun.diffuse,
                "headlight_diffuse": head.diffuse, "headlight_ambient": head.ambient,
                "geom_matid": m.geom_matid, "mat_rgba": m.mat_rgba, "geom_rgba": m.geom_rgba}

    def reset(self, seed=None, options=None):
        # the last episode ends here, so that a reset that fails leaves none to step
        self._done, self.target, self.instruction, self.targets = True, None, None, ()
        _check(options is None or isinstance(options, dict), f"options={options!r}: expected a "
               "dict such as {'perturbation': ('camera', 3)}, or None")
        options = options or {}
        _check(not (unknown := sorted(set(options) - {"perturbation", "target"})),
               f"unknown reset options {unknown}: valid keys are 'perturbation', 'target'")
        if seed is None:  # gymnasium's rule: continue the generator the last seed started
            self._seed_rng = self._seed_rng or np.random.default_rng()
            seed = int(self._seed_rng.integers(2**31))
        else:
            _check(_is_int(seed) and seed >= 0, f"seed={seed!r}: expected an integer >= 0, "
                   "or None for the next of the env's own")
            seed = int(seed)
            self._seed_rng = np.random.default_rng(seed)
        category, level = None, 0
        if (perturbation := options.get("perturbation")) is not None:
            _check(isinstance(perturbation, (tuple, list)) and len(perturbation) == 2,
                   f"perturbation={perturbation!r}: expected a (category, level) pair such as "
                   "('camera', 3), or None")
            category, level = perturbation
            _check(category in CATEGORIES,
                   f"unknown perturbation category {category!r}: use one of {CATEGORIES}")
            _check(_is_int(level) and 1 <= level <= 5,
                   f"perturbation level {level!r}: use an integer 1..5")
            level = int(level)
        _check((target := options.get("target")) is None or target in COLORS,
               f"unknown target colour {target!r}: use one of {COLORS}")

        m, d, cfg = self.model, self.data, self.cfg
        for key, view in self._perturbable().items():
            view[:] = self._nominal[key]
        self._corruption, self._motion_dir = None, (0, 1)
        # the nominal scene from the seed; a perturbation draws from its own stream
        rng = np.random.default_rng(seed)
        jitter = rng.uniform(-cfg.home_jitter_m, cfg.home_jitter_m, size=3)
        scene = {"hand": np.array(cfg.home) + jitter, "target": COLORS[rng.integers(len(COLORS))]}
        two = cfg.n_steps == 2  # its draws follow the first cube's, one-step scenes are unchanged
        scene["second"] = [c for c in COLORS if c != scene["target"]][rng.integers(2)] if two else None
        templates = TWO_STEP_TEMPLATES if two else TRAIN_TEMPLATES
        scene.update(template=templates[rng.integers(len(templates))], color_words=None,
                     objects=_layout(rng, cfg), grip_start=0.0)
        if target is not None:  # drawn all the same, so the rest of the scene is the seed's
            if scene["second"] == target:
                scene["second"] = scene["target"]
            scene["target"] = target
        if category is not None:  # its own stream, which the noise category's draws continue
            prng = np.random.default_rng([seed, 1 + CATEGORIES.index(category), level])
            rows = TWO_STEP_LANGUAGE if two and category == "language" else PERTURBATIONS[category]
            setting = _sample_setting(rows[level - 1], prng)
            APPLY[category](self, scene, setting, prng)
            self._noise_rng = prng
        target = scene["target"]
        m.geom_rgba[m.geom("cylinder").id] = RGBA[target]  # the same-colour other-shape distractor

        mujoco.mj_resetData(m, d)  # then the scene, written into it
        objects = scene["objects"]
        d.mocap_pos[self._plate_mocap] = (*objects["plate"][:2], 0.0)
        for i, name in enumerate(self._objects):
            adr = m.jnt_qposadr[m.body(name).jntadr[0]]
            if name in objects:
                x, y, yaw = objects[name]
                d.qpos[adr:adr + 7] = (x, y, CUBE_HALF, np.cos(yaw / 2), 0, 0, np.sin(yaw / 2))
            else:  # parked under the table, out of every view, floating and without contacts
                d.qpos[adr:adr + 7] = (-0.15 + 0.06 * i, 0.0, -0.3, 1, 0, 0, 0)
            geom = m.geom(name).id
            m.geom_contype[geom] = m.geom_conaffinity[geom] = int(name in objects)
            m.body_gravcomp[m.body(name).id] = float(name not in objects)
        d.qpos[self._hand_qadr:self._hand_qadr + 3] = d.mocap_pos[self._hand_mocap] = scene["hand"]
        d.qpos[self._finger_qadr] = FINGER_OPEN * (1.0 - scene["grip_start"])
        self._grip_closed = scene["grip_start"] >= 1.0
        d.ctrl[:] = 0.0 if self._grip_closed else FINGER_OPEN
        mujoco.mj_forward(m, d)

        self.seed, self.t, self._done = seed, 0, False
        self.target, self.perturbation = target, (category, level) if category else None
        self.targets = (target, scene["second"]) if two else (target,)
        # two steps: the first cube's spot is on its own side of the plate, along x
        self._spot_side = 1.0 if objects[f"cube_{target}"][0] >= objects["plate"][0] else -1.0
        self.instruction = _format_instruction(scene["template"], target, scene["color_words"],
                                               scene["second"])
        return self._observe(), self._info(False)

    def step(self, action):
        self._require_episode()
        if self._done:
            raise RuntimeError("step() called after the episode ended: call reset() first")
        action = np.asarray(action, dtype=np.float64)
        _check(action.shape == (ACTION_DIM,), f"action must have shape ({ACTION_DIM},) = "
               f"[dx, dy, dz, grip], got shape {action.shape}")
        _check(np.all(np.isfinite(action)),
               f"action of shape ({ACTION_DIM},) must be finite, got {action.tolist()}")
        d = self.data
        d.mocap_pos[self._hand_mocap], self._grip_closed = action_to_ee_target(
            d.mocap_pos[self._hand_mocap].copy(), self.ee_pos(), np.clip(action, -1, 1), self.cfg)
        d.ctrl[:] = 0.0 if self._grip_closed else FINGER_OPEN
        mujoco.mj_step(self.model, d, nstep=round(1 / (self.cfg.control_hz * self.cfg.timestep)))
        self.t += 1
        done = self.steps_done()
        self.target = self.targets[min(done, len(self.targets) - 1)]
        success = done == len(self.targets)
        truncated = self.t >= self.cfg.step_limit and not success
        self._done = success or truncated
        obs, info = self._observe(), self._info(success, done)
        reward = (4 * min(done, len(self.targets) - 1) + STAGES.index(info["stage"])) / (
            4.0 * len(self.targets))  # one step: STAGES.index(stage) / 4
        return obs, reward, success, truncated, info

    def close(self):
        if self._renderer is not None:
            _release_renderer(self)
            self._renderer = None

    def _require_episode(self):
        if self.target is None:
            raise RuntimeError("no episode in progress (none yet, or the last reset failed): "
                               "call reset() first")

    def ee_pos(self):
        self._require_episode()
        return self.data.xpos[self._hand_body].copy()

    def finger_gap(self):
        self._require_episode()
        return float(sum(self.data.qpos[a] for a in self._finger_qadr))

    def grip_closed(self):
        self._require_episode()
        return self._grip_closed

    def cube_positions(self):
        """{colour: xyz} of the three cubes (m)."""
        self._require_episode()
        return {c: self.data.xpos[self.model.body(f"cube_{c}").id].copy() for c in COLORS}

    def steps_done(self) -> int:
        """The pick-and-place steps completed, in order: the named cubes at rest on the plate."""
        self._require_episode()
        return next((k for k, c in enumerate(self.targets) if not self.is_success(c)),
                    len(self.targets))

    def release_point(self):
        """(xyz on the plate's top, radius): where the expert releases env.target. One step: the
        plate's centre, RELEASE_RADIUS; two: the first cube's spot on its side, the second's
        opposite where the first cube lies, SPOT_RADIUS. The plate as privileged_state has it."""
        plate = self.privileged_state()[3:].astype(np.float64)
        if len(self.targets) == 1:
            return plate, RELEASE_RADIUS
        if self.target == self.targets[0]:
            return plate + [self._spot_side * SPOT_OFFSET, 0.0, 0.0], SPOT_RADIUS
        side = np.sign(self.cube_positions()[self.targets[0]][0] - plate[0]) or 1.0
        return plate - [side * SPOT_OFFSET, 0.0, 0.0], SPOT_RADIUS

    def plate_top(self):
        """Centre of the plate's top surface (m)."""
        self._require_episode()
        return self.data.mocap_pos[self._plate_mocap] + np.array([0.0, 0.0, 2 * PLATE_HALF_HEIGHT])

    def privileged_state(self):
        """float32 (6,): env.target's centre xyz (two steps: the step in progress's cube), the
        plate's top-surface centre xyz (m)."""
        cube = self.cube_positions()[self.target]
        return np.concatenate([cube, self.plate_top()]).astype(np.float32)

    def finger_contacts(self, color=None):
        """Set of finger geom ids touching the named (default: target) cube."""
        self._require_episode()
        cube, d = self.model.geom(f"cube_{color or self.target}").id, self.data
        pairs = zip(d.contact.geom1[:d.ncon], d.contact.geom2[:d.ncon])
        return {int(b) for g1, g2 in pairs for a, b in ((g1, g2), (g2, g1))
                if a == cube and b in self._finger_geoms}

    def grasped(self):
        """Both fingers on the target with the grip closed."""
        return self.grip_closed() and len(self.finger_contacts()) == 2

    def on_plate(self, color=None):
        """The cube lies on the plate (position only; `is_success` also needs release and rest)."""
        cube, plate = self.cube_positions()[color or self.target], self.plate_top()
        return (np.linalg.norm(cube[:2] - plate[:2]) < self.cfg.plate_radius - 0.01
                and abs(cube[2] - (plate[2] + CUBE_HALF)) < 0.01)

    def is_success(self, color=None):
        self._require_episode()
        color = color or self.target
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_BODY,
                                 self.model.body(f"cube_{color}").id, vel, 0)
        at_rest = np.linalg.norm(vel[3:]) < 0.02 and np.linalg.norm(vel[:3]) < 0.5
        return bool(self.on_plate(color) and not self.finger_contacts(color) and at_rest)

    def _render(self, camera):
        """One camera's image from this env's model and state, drawn by the shared renderer."""
        mujoco.mjv_updateScene(self.model, self.data, _SCENE_OPTION, None, self._cameras[camera],
                               mujoco.mjtCatBit.mjCAT_ALL, self._renderer.scene)
        return self._renderer.render()

    def _observe(self):
        c = self._corruption
        proprio = np.concatenate([self.ee_pos(), [self.finger_gap()]]).astype(np.float32)
        if c is not None and c["proprio_std"] > 0:
            proprio += self._noise_rng.normal(0, c["proprio_std"], PROPRIO_DIM).astype(np.float32)
        obs = {"instruction": self.instruction, "proprio": proprio}  # proprio (PROPRIO_DIM,)
        if self._renderer is not None:
            agentview = self._render("agentview")
            if c is not None:
                agentview = corrupt(agentview, c, c["kind"], self._noise_rng, self._motion_dir)
            obs["agentview"], obs["wrist"] = agentview, self._render("wrist")
        return obs

    def _info(self, success, steps_done=0):
        cube, stage = self.cube_positions()[self.target], "none"
        if success:
            stage = "placed"
        elif self.grasped():
            stage = "lifted" if cube[2] > CUBE_HALF + 0.03 else "grasped"
        elif np.linalg.norm(self.ee_pos() - cube) < 0.02:
            stage = "reached"
        return {"is_success": success, "stage": stage, "target": self.target,
                "steps_done": steps_done,
                "privileged": self.privileged_state(), "seed": self.seed,
                "perturbation": self.perturbation}


# --- Scripted expert: stateless, on privileged state; it re-plans from whatever happened -------
TRAVEL_Z = 0.10  # grasp-point height for moving sideways (held cube clears the others)
FINGER_HALF_WIDTH = 0.01  # finger pads span +-1 cm along x around the grasp point
GRIP_MARGIN = 0.003  # slack kept on every gate below (finger compliance, a cube nudged closing)
DESCEND_RADIUS = 0.02  # xy error (m) under which the hand descends; it keeps centring on the way
# 3.2 cm: a cube released this near the plate centre rests in the success circle, even tipped
RELEASE_RADIUS = PLATE_RADIUS - 0.01 - CUBE_HALF - GRIP_MARGIN


def grasp_ready(env, cube, hand) -> bool:
    """Whether closing the open fingers takes the cube (it fits between them, the pads reach it)."""
    w, _, _, z = env.data.xquat[env.model.body(f"cube_{env.target}").id]
    yaw = 2 * np.arctan2(z, w)
    half = CUBE_HALF * (abs(np.cos(yaw)) + abs(np.sin(yaw)))  # of its footprint: 2 to 2.8 cm
    e = np.abs(cube[:2] - hand[:2])
    return bool(e[1] + half < FINGER_OPEN - GRIP_MARGIN
                and e[0] < half - FINGER_HALF_WIDTH + GRIP_MARGIN
                and hand[2] - cube[2] < CUBE_HALF / 2)


def expert_action(env) -> np.ndarray:
    """float32 (4,): above the cube, down, close, lift, above the plate, down, open, retreat. Its
    gates come from geometry (`grasp_ready`, RELEASE_RADIUS), not mm: a policy imitating it with a
    position estimate 1-2 cm off still closes and releases. Two steps: the same for env.target,
    released at env.release_point() (its spot, SPOT_RADIUS), then the same for the second."""
    cube = env.privileged_state()[:3].astype(np.float64)  # the cube of the step in progress
    plate, release = env.release_point()  # (3,), m: the plate's centre, or two steps' spot
    hand, gap = env.ee_pos(), env.finger_gap()
    close = env.grasped()  # holding the cube: keep it closed unless releasing it below
    if close:
        err = np.linalg.norm(plate[:2] - hand[:2])
        place_z = plate[2] + CUBE_HALF + 0.004
        if err > release:
            lift_first = hand[2] < TRAVEL_Z - 0.01 and err > release + 0.01
            goal = np.array([*(hand[:2] if lift_first else plate[:2]), TRAVEL_Z])
        else:
            goal = np.array([*plate[:2], place_z])
            close = hand[2] - place_z > 0.01  # release within 1 cm of resting on the plate
    elif env.on_plate():
        goal = np.array([*hand[:2], TRAVEL_Z + 0.04])  # released: retreat upwards, open
    else:
        err = np.linalg.norm(cube[:2] - hand[:2])
        at_grasp = grasp_ready(env, cube, hand)
        if env.grip_closed() and at_grasp and gap > 2 * CUBE_HALF - 0.006:
            goal, close = np.array([*cube[:2], cube[2]]), True  # closing: wait for both contacts
        elif err > DESCEND_RADIUS:
            lift_first = hand[2] < TRAVEL_Z - 0.015 and err > DESCEND_RADIUS + 0.01
            goal = np.array([*(hand[:2] if lift_first else cube[:2]), TRAVEL_Z])
        else:
            goal = np.array([*cube[:2], cube[2]])
            # close only from a fully open gripper (after a miss it reopens first)
            close = at_grasp and gap > 2 * FINGER_OPEN - 0.006 and not env.grip_closed()
    delta = np.clip((goal - hand) / env.cfg.max_delta_m, -1.0, 1.0)
    return np.array([*delta, 1.0 if close else -1.0], dtype=np.float32)


def rollout(envs, seeds, policy, options_for=None, record=False, progress=None):
    """Closed-loop episodes of any policy, one per seed, len(envs) at a time in lockstep. policy:
    reset(n) at the start of each wave of n episodes, then every step select_actions(observations,
    slots) -> actions (len(slots), ACTION_DIM) for the live envs (slot j = envs[j]).
    options_for(seed, env) -> reset options; progress(done, successes) after each wave. Returns
    {"success_rate", "n_success", "n_episodes", "mean_length", "failures_by_stage", "episodes": a
    dict per seed (its stages, steps done, the cube nearest the hand, those on the plate and
    those off the table at the end), "clips": with record, a success's and a failure's frames}.
    best_stage is of the step after the furthest done; target, that of the step in progress at
    the end (the first cube again if it has left the plate)."""
    results, clips = [], {}
    for w0 in range(0, len(seeds), len(envs)):
        wave = [int(s) for s in seeds[w0:w0 + len(envs)]]
        obs = [env.reset(seed=s, options=options_for(s, env) if options_for else None)[0]
               for env, s in zip(envs, wave)]
        n = len(wave)
        frames, done, infos = [[] for _ in range(n)], [None] * n, [None] * n
        best, steps = [0] * n, [0] * n  # the furthest step done, its successor's furthest stage
        policy.reset(n)
        while any(d is None for d in done):
            live = [j for j in range(n) if done[j] is None]
            actions = policy.select_actions([obs[j] for j in live], live)
            for j, action in zip(live, actions):
                if record:
                    frames[j].append(np.concatenate([obs[j]["agentview"], obs[j]["wrist"]], 1))
                obs[j], _, terminated, truncated, infos[j] = envs[j].step(action)
                k = infos[j]["steps_done"]
                if k > steps[j]:  # a step completed: the next one's stages start from none
                    steps[j], best[j] = k, 0
                if k == steps[j]:  # not while a cube placed earlier is off the plate again
                    best[j] = max(best[j], STAGES.index(infos[j]["stage"]))
                if terminated or truncated:
                    done[j] = bool(terminated)
        for j, (env, seed) in enumerate(zip(envs, wave)):  # each env still holds its last state
            cubes, hand = env.cube_positions(), env.ee_pos()
            nearest = min(cubes, key=lambda c: np.linalg.norm(cubes[c] - hand))
            results.append({"seed": seed, "success": done[j], "steps": env.t,
                            "instruction": env.instruction, "target": env.target,
                            "best_stage": STAGES[best[j]], "final_stage": infos[j]["stage"],
                            "steps_done": steps[j], "n_steps": len(env.targets),
                            "targets": list(env.targets), "nearest_cube_at_end": nearest,
                            "on_plate_at_end": [c for c in COLORS if env.on_plate(c)],
                            "off_table_at_end": [c for c in COLORS if off_table(cubes[c])]})
            if record and (kind := "success" if done[j] else "failure") not in clips:
                clips[kind] = (frames[j], obs[j]["instruction"])
        if progress is not None:
            progress(len(results), sum(r["success"] for r in results))
    return {**summarise(results), "clips": clips}


def wilson(k: int, n: int, z: float = 1.96):
    """Wilson score 95% interval for k successes in n trials."""
    if n == 0:
        return (float("nan"), float("nan"))
    p = k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def write_gif(clips: dict, path: str, scale: int = 3):
    """rollout's clips as a GIF at path: both cameras side by side, the instruction and the
    outcome on top; success first, then failure. Nothing is written without clips."""
    from PIL import Image, ImageDraw
    frames = []
    for key in [k for k in ("success", "failure") if k in clips]:
        images, instruction = clips[key]
        for im in images:
            h, w, _ = im.shape
            canvas = Image.new("RGB", (w * scale, h * scale + 28), "black")
            canvas.paste(Image.fromarray(im).resize((w * scale, h * scale), Image.NEAREST), (0, 28))
            draw = ImageDraw.Draw(canvas)
            draw.text((4, 2), instruction, fill="white")
            draw.text((4, 14), f"{key} (agentview | wrist)",
                      fill=(90, 230, 90) if key == "success" else (240, 90, 90))
            frames.append(canvas)
    if frames:  # one palette for every frame, from a sample of them (a tenth of the time of
        sample = frames[::max(1, len(frames) // 16)]  # PIL's palette per frame)
        strip = Image.new("RGB", (frames[0].width, frames[0].height * len(sample)))
        for k, frame in enumerate(sample):
            strip.paste(frame, (0, k * frame.height))
        palette = strip.quantize(colors=256)
        frames = [f.quantize(palette=palette, dither=Image.Dither.NONE) for f in frames]
        frames[0].save(path, save_all=True, append_images=frames[1:], duration=50, loop=0)


def off_table(xyz) -> bool:
    """A cube below the table's top or beyond its edges: dropped, pushed or thrown off it."""
    return bool(xyz[2] < 0 or abs(xyz[0]) > TABLE_HALF[0] or abs(xyz[1]) > TABLE_HALF[1])


def summarise(results: list) -> dict:
    """rollout's figures of its per-episode dicts (of one rollout, or of several joined)."""
    k, failed = sum(r["success"] for r in results), [r for r in results if not r["success"]]
    stages = {st: sum(r["best_stage"] == st for r in failed) for st in STAGES[:-1]}
    stages["hand_at_another_cube"] = sum(r["nearest_cube_at_end"] != r["target"] for r in failed)
    stages["other_cube_on_plate"] = sum(any(c not in r["targets"][:r["steps_done"] + 1] for c in
                                            r["on_plate_at_end"]) for r in failed)  # not yet due
    stages["cube_off_table"] = sum(bool(r.get("off_table_at_end")) for r in failed)
    n_steps = max([r.get("n_steps", 1) for r in results], default=1)  # two steps: 2
    return {"success_rate": k / max(len(results), 1), "n_episodes": len(results), "n_success": k,
            "step_success": [sum(r.get("steps_done", r["success"]) >= s for r in results)
                             for s in range(1, n_steps + 1)],  # episodes with s steps done
            "mean_length": float(np.mean([r["steps"] for r in results])) if results else 0.0,
            "failures_by_stage": stages, "episodes": results}


def _run_episodes(args, env):
    """Expert episodes, one per seed, in env (PickPlaceEnv(cfg)): a chunk of collect_demos."""
    seeds, cfg, noise, options = args
    episodes = []
    for seed in seeds:
        obs, info = env.reset(seed=seed, options=options)
        noise_rng = np.random.default_rng([seed, 104729])
        images = [k for k in ("agentview", "wrist") if k in obs]
        record = {k: [] for k in images + ["proprio", "actions", "executed", "privileged", "cubes"]}
        terminated = truncated = False
        while not (terminated or truncated):
            clean = expert_action(env)
            executed = clean.copy()
            if noise > 0:
                executed[:3] = np.clip(clean[:3] + noise_rng.normal(0, noise, size=3), -1, 1)
            now = {**obs, "actions": clean, "executed": executed, "privileged": info["privileged"],
                   "cubes": np.concatenate([env.cube_positions()[c] for c in COLORS])}
            for k, frames in record.items():
                frames.append(now[k])
            obs, _, terminated, truncated, info = env.step(executed)
        episode = {"seed": seed, "instruction": env.instruction, "target": env.target}
        for k, v in record.items():
            episode[k] = np.stack(v).astype(np.uint8 if k in images else np.float32)
        episodes.append({**episode, "success": bool(terminated), "length": len(record["actions"])})
    return episodes


def collect_demos(n, seed, cfg=SimConfig(), noise=0.0, workers=1, progress=None, options=None):
    """n expert episodes, ended at success or max_steps; episode j uses seed + j, for any number
    of workers. Each: {"seed", "instruction", "target", "agentview" and "wrist" uint8 (T,S,S,3)
    (not with cfg.render=False), "proprio" float32 (T,PROPRIO_DIM), "actions" float32 (T,4) the
    clean expert label at each visited state, "executed" float32 (T,4) what ran (clean xyz +
    N(0, noise), clipped: DART-style), "privileged" float32 (T,6), "cubes" float32 (T,9) the red,
    green, blue cube centres (m), "success", "length"}. progress(done, total); options: reset's."""
    _check(_is_int(n) and n >= 0, f"n={n!r}: expected a number of episodes >= 0")
    _check(noise >= 0, f"noise={noise}: expected an action noise std >= 0")
    seeds = [seed + j for j in range(n)]
    chunk = max(1, min(25, n // (4 * max(1, workers))))  # a few chunks per worker, for progress
    jobs = [(seeds[i:i + chunk], cfg, noise, options) for i in range(0, n, chunk)]
    batches = {}

    def done(k, batch):
        batches[k] = batch
        if progress is not None:
            progress(sum(map(len, batches.values())), n)
    if workers > 1 and len(jobs) > 1:
        _in_workers(jobs, workers, done)
    else:
        with contextlib.closing(PickPlaceEnv(cfg)) as env:  # one env (and renderer) for all
            for k, job in enumerate(jobs):
                done(k, _run_episodes(job, env))
    return [e for k in sorted(batches) for e in batches[k]]  # in seed order


def _in_workers(jobs, workers, done):
    """done(k, _run_episodes(jobs[k], env)) as each job finishes in worker processes that each run
    every workers-th job and send it back over a pipe of their own. No lock is shared: a worker
    killed at any moment (the whole group's SIGTERM) cannot leave this process waiting, as a
    multiprocessing.Pool can; on any exception, Ctrl-C included, the workers are killed."""
    ctx = multiprocessing.get_context("spawn")  # a fork would inherit this process's GL contexts
    procs, pipes = [], {}  # pipes: reader -> (its worker, the jobs it has still to send)
    try:
        for w in range(min(workers, len(jobs))):
            reader, writer = ctx.Pipe(duplex=False)
            mine = [(k, jobs[k]) for k in range(w, len(jobs), workers)]
            procs.append(ctx.Process(target=_demo_worker, args=(writer, mine), daemon=True))
            procs[-1].start()
            writer.close()  # the worker's end alone: its exit shows here as the pipe's end
            pipes[reader] = (procs[-1], len(mine))
        for _ in jobs:
            reader = multiprocessing.connection.wait(list(pipes))[0]
            proc, left = pipes.pop(reader)
            try:
                k, batch = reader.recv()
            except (EOFError, OSError):  # the pipe ended, or ended within a message
                proc.join(timeout=5)
                raise ChildProcessError(f"a demo worker stopped (exit code {proc.exitcode}) "
                                        f"before its episodes were done") from None
            if k is None:  # the worker's own error, raised here as Pool would
                raise batch
            done(k, batch)
            if left > 1:
                pipes[reader] = (proc, left - 1)
    finally:  # done, failed or interrupted: no worker outlives this
        for proc in procs:
            if proc.pid is not None:  # started
                proc.kill()
                proc.join()


def _demo_worker(writer, jobs):
    """A worker of _in_workers: leaves Ctrl-C to the parent (which kills it), sends each job's
    (k, episodes) as it finishes, or (None, the exception) that stopped it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        env = PickPlaceEnv(jobs[0][1][1])  # one env (and renderer) for all its jobs
        for k, job in jobs:
            writer.send((k, _run_episodes(job, env)))
    except Exception as e:  # noqa: BLE001 (the parent raises it)
        writer.send((None, e))
    writer.close()


# --- Demos on disk: a cache named by all that decides them, shared by runs side by side ------
DEMO_KEYS = ("agentview", "wrist", "proprio", "actions", "privileged", "cubes")  # one row a frame


def demo_cache_path(cache_dir, cfg, seed, n, noise):
    """A file named by a hash of all that decides the demos, sim.py's source included."""
    with open(__file__, "rb") as f:
        source = hashlib.sha256(f.read()).hexdigest()
    key = json.dumps({"sim": dataclasses.asdict(cfg), "seeds": [seed, n], "noise": noise,
                      "source": source}, sort_keys=True)
    return os.path.join(cache_dir, f"demos-{hashlib.sha256(key.encode()).hexdigest()[:16]}.npz")


def cached_demos(n, seed, cfg, noise, workers, cache_dir, progress=None, log=print):
    """collect_demos(n, seed, cfg, noise, workers) without its failed episodes, flattened into
    frames (DEMO_KEYS; per episode "lengths", "success", "instructions", "seeds"), and "cache":
    its path. Collected once under a lock while other processes wait; a damaged cache again."""
    path, demos = demo_cache_path(cache_dir, cfg, seed, n, noise), None
    if not os.path.exists(path) and (lock := claim_collection(path, log)) is not None:
        try:
            episodes = collect_demos(n, seed, cfg, noise, workers, progress)
            demos = {k: np.concatenate([e[k] for e in episodes]) for k in DEMO_KEYS}
            for key, name in (("lengths", "length"), ("success", "success"),
                              ("instructions", "instruction"), ("seeds", "seed")):
                demos[key] = np.array([e[name] for e in episodes])
            def save(tmp):
                with open(tmp, "wb") as f:  # a file object: np.savez would add ".npz" to a name
                    np.savez(f, **demos)
            write_atomic(path, save, "the demo cache")
        finally:
            lock.release()
    try:
        if demos is None:  # collected by another process, or earlier: read them
            with np.load(path) as data:
                demos = {k: data[k] for k in data.files}
        count, frames = len(demos["lengths"]), int(demos["lengths"].sum())  # KeyError: one missing
        if any(len(demos[k]) != (frames if k in DEMO_KEYS else count)
               for k in (*DEMO_KEYS, "success", "instructions", "seeds")):
            raise ValueError("array lengths disagree")
    except Exception as e:  # noqa: BLE001 (any failure to read is damage: BadZipFile, KeyError...)
        log(f"[demos] demo cache {path} is damaged ({type(e).__name__}: "
            f"{str(e).splitlines()[0] if str(e) else 'unreadable'}): deleting it and collecting "
            "the demos again")
        os.remove(path)
        return cached_demos(n, seed, cfg, noise, workers, cache_dir, progress, log)
    ok = demos["success"].astype(bool)  # the (rare) failed episodes would teach the failure
    frame_ok = np.repeat(ok, demos["lengths"])  # (frames,)
    return {**{k: v[frame_ok if k in DEMO_KEYS else ok] for k, v in demos.items()}, "cache": path}


def write_atomic(path, write, what="file"):
    """write(tmp) into <name>.<pid>.<random>.tmp beside path, then rename: a crash or a full disk
    loses nothing. A dead process's leftover temp files are removed, never a live one's."""
    directory, name = os.path.split(os.path.abspath(path))
    os.makedirs(directory, exist_ok=True)
    for stale in os.listdir(directory):
        pid = stale[len(name) + 1:].split(".")[0]
        if stale.startswith(name + ".") and stale.endswith(".tmp") and pid.isdigit() \
                and not pid_alive(int(pid)):
            with contextlib.suppress(OSError):
                os.remove(os.path.join(directory, stale))
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=f"{name}.{os.getpid()}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)
    except OSError as e:
        raise OSError(e.errno, f"cannot write {what} {path} ({e.strerror}); the file there "
                               f"before, if any, is intact") from None
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def pid_alive(pid):
    """Whether process `pid` may still run; always on Windows (its os.kill would send a signal)."""
    if os.name != "posix":
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError, ValueError):
        return pid > 0
    return True


def try_lock(path):
    """An acquired `filelock.FileLock` on `path`, or None when another process holds it. The OS
    lock dies with its holder (a crash, SIGKILL): none is ever stale. train.py, study.py use it."""
    lock = filelock.FileLock(path, timeout=0)
    with contextlib.suppress(filelock.Timeout):
        lock.acquire()
        return lock
    return None


def claim_collection(path, log=print):
    """The held path.lock when this process should collect the demos; None once another has."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    lock = try_lock(path + ".lock")
    if lock is None:
        log(f"[demos] another process is collecting these demos ({path}); waiting for it")
        lock = filelock.FileLock(path + ".lock")
        lock.acquire()  # blocks until the collector ends, however it ends
    if os.path.exists(path):  # written by the process we waited for
        lock.release()
        return None
    return lock


# --- Scenes no demo or evaluation uses: the pretraining questions' (pretrain.py), the probe's ---
# The questions use training words and "where does ... sit", so held_out_words stay unseen.
VQA_SEED = 2_147_400_000  # scene seeds from here: above every demo (train.MAX_SEED) and eval seed
VQA_HELD_OUT = 50_000  # held-out questions ask about scenes VQA_SEED + VQA_HELD_OUT + j (j < 1000)
VQA_PROBE = 60_000  # pretrain.layer_probe's scenes: VQA_SEED + VQA_PROBE + j


def held_out_words() -> list:
    """The words of the language suite's instructions that no training instruction uses."""
    train = {w for t in all_instructions(0) for w in instruction_words(t)}
    return sorted({w for t in all_instructions() for w in instruction_words(t)} - train)


# --- python sim.py: expert success per category, speed, and a picture of the suite -----------
def build_parser():
    """python sim.py's flags: the report's own, then SimConfig's scalar fields (--image-size 96)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=50, help="per condition (default 50)")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed (default 0)")
    parser.add_argument("--out", default="runs/sim", help="for sim_grid.png (default runs/sim)")
    for f in dataclasses.fields(SimConfig):
        if f.type in (int, float, str):
            parser.add_argument(f"--{f.name.replace('_', '-')}", dest=f.name, type=f.type,
                                default=f.default, choices=TASKS if f.name == "task" else None,
                                help=f"SimConfig.{f.name} (default {f.default})")
    return parser


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error(f"--episodes {args.episodes}: expected a positive integer")
    try:
        cfg = SimConfig(**{f.name: getattr(args, f.name) for f in dataclasses.fields(SimConfig)
                           if hasattr(args, f.name)})
    except ValueError as e:
        parser.error(str(e))
    os.makedirs(args.out, exist_ok=True)
    from PIL import Image, ImageDraw

    print(f"{cfg.task}: expert success over {args.episodes} seeds from {args.seed} (render off)")
    for name, perturbation in [("nominal", None)] + [(f"{c} 5", (c, 5)) for c in CATEGORIES]:
        eps = collect_demos(args.episodes, args.seed, dataclasses.replace(cfg, render=False),
                            options={"perturbation": perturbation})
        print(f"  {name:<12}  success {np.mean([e['success'] for e in eps]):6.1%}  "
              f"mean length {np.mean([e['length'] for e in eps]):5.1f}", flush=True)

    env, steps, elapsed, seed = PickPlaceEnv(dataclasses.replace(cfg, render=True)), 0, 0.0, 0
    while elapsed < 3.0:  # whole expert episodes; only env.step is timed
        env.reset(seed=seed)
        seed, done = seed + 1, False
        while not done:
            action, t0 = expert_action(env), time.perf_counter()
            done = any(env.step(action)[2:4])  # terminated or truncated
            elapsed, steps = elapsed + time.perf_counter() - t0, steps + 1
    print(f"env steps/s with both {cfg.image_size} px renders, one process: {steps / elapsed:.0f}")

    # the grid, 5 a row: nominal, then each category at levels 3 and 5, after 6 expert steps
    conditions = [("nominal", None)] + [(f"{c} {lv}", (c, lv)) for c in CATEGORIES for lv in (3, 5)]
    s = 2 * cfg.image_size  # a tile: its label over (agentview | wrist) at twice the size
    grid = Image.new("RGB", (5 * (2 * s + 6), (len(conditions) + 4) // 5 * (s + 20)), "white")
    for i, (name, perturbation) in enumerate(conditions):
        obs, _ = env.reset(seed=args.seed, options={"perturbation": perturbation})
        for _ in range(6):
            obs, *_ = env.step(expert_action(env))
        x, y = i % 5 * (2 * s + 6), i // 5 * (s + 20)
        ImageDraw.Draw(grid).text((x + 2, y + 1), name, fill="black")
        pair = np.concatenate([obs["agentview"], obs["wrist"]], axis=1).repeat(2, 0).repeat(2, 1)
        grid.paste(Image.fromarray(pair), (x, y + 14))
    env.close()
    grid.save(path := os.path.join(args.out, "sim_grid.png"))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
