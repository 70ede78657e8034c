//! `block-disassembly`: 2-4 stacks of 2-3 press-fit blocks of random colours stand at random
//! places in the middle of the table; the robot pulls each stack apart with both hands and
//! sorts every block onto the plate of its colour (plates are at random places on either side).
//!
//! Units: millimetres; one step is one control period (10 Hz by default).
//!
//! Action (8): `[left_dx_mm, left_dy_mm, left_dz_mm, left_gripper, right_dx_mm, right_dy_mm,
//! right_dz_mm, right_gripper]`, deltas clipped to ±[`MAX_STEP_MM`] per step, gripper commands
//! in `[0, 1]` (below 0.5 closes).
//! State (8): `[left_x_mm, left_y_mm, left_z_mm, left_gripper_opening, right_x_mm, right_y_mm,
//! right_z_mm, right_gripper_opening]`.
//!
//! Reach: the left arm reaches `x <= 60 mm`, the right arm `x >= -60 mm`; the band between is
//! shared. Pulling a stack apart needs both hands: one holds the lower block while the other
//! lifts the upper one; lifting a stack held by one hand lifts it whole (press fit). Putting a
//! block down in the shared band and regrasping it with the other hand is allowed.

use crate::math::{dist_xy, step_towards, V3};
use crate::profile::{chance, Noise, ProfileParams};
use crate::render::{BoxPrim, Camera, Rasterizer};
use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use valuerl_core::rng::stream_rng;
use valuerl_core::{
    ActionChunk, Agent, Env, EnvSpec, ErrorEvent, Observation, OperatorProfile, StepInfo,
    StepResult,
};

/// Block edge length (mm).
pub const BLOCK_MM: f32 = 30.0;
const HALF: f32 = BLOCK_MM / 2.0;
/// Largest translation per step (mm).
pub const MAX_STEP_MM: f32 = 15.0;
/// The left arm reaches `x <= REACH_MM`, the right arm `x >= -REACH_MM`.
pub const REACH_MM: f32 = 60.0;
const PLATE_HALF: V3 = [36.0, 36.0, 2.0];
const PLATE_TOP: f32 = 4.0;
const HANDOVER: [f32; 2] = [0.0, -140.0];
/// Pulling faster than this (mm per step) may make the pulled block tumble away.
pub const SAFE_PULL_MM: f32 = 6.0;

/// Block colours.
pub const COLORS: [(&str, [u8; 3]); 6] = [
    ("red", [200, 40, 40]),
    ("green", [40, 170, 60]),
    ("blue", [40, 80, 210]),
    ("yellow", [225, 200, 40]),
    ("purple", [140, 60, 170]),
    ("orange", [235, 130, 30]),
];

/// Configuration of the block-disassembly simulation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct BlockConfig {
    /// Fewest stacks.
    pub min_stacks: usize,
    /// Most stacks.
    pub max_stacks: usize,
    /// Camera image size in pixels (64, 96 or 128).
    pub image_size: u32,
    /// Render camera views (off for fast simulation).
    pub render: bool,
    /// Control rate (Hz).
    pub fps: u32,
    /// Time limit (steps).
    pub max_steps: usize,
    /// Probability that a block pulled faster than [`SAFE_PULL_MM`] tumbles away.
    pub tumble_rate: f32,
}

impl Default for BlockConfig {
    fn default() -> Self {
        BlockConfig {
            min_stacks: 2,
            max_stacks: 4,
            image_size: 64,
            render: true,
            fps: 10,
            max_steps: 1500,
            tumble_rate: 0.5,
        }
    }
}

/// A rigid press-fit group of blocks (bottom to top).
#[derive(Debug, Clone, PartialEq)]
pub struct Group {
    /// Block indices, bottom first.
    pub blocks: Vec<usize>,
    /// Centre of the bottom block (mm).
    pub base: V3,
}

/// One arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arm {
    /// Grasp point (mm).
    pub pos: V3,
    /// Opening in `[0, 1]`.
    pub grip: f32,
    grip_cmd: f32,
    /// Held block (the group that contains it moves with the arm).
    pub held: Option<usize>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ErrKind {
    MissedGrasp(usize),
    Tumble,
    WrongPlate(usize),
    WholeStack(usize),
}

impl ErrKind {
    fn name(self) -> &'static str {
        match self {
            ErrKind::MissedGrasp(_) => "missed-grasp",
            ErrKind::Tumble => "tumble",
            ErrKind::WrongPlate(_) => "wrong-plate",
            ErrKind::WholeStack(_) => "stack-not-disassembled",
        }
    }
}

/// One subgoal of the plan: grasp / pull apart / place, about one block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Sub {
    /// Hold `below` and grasp `block` (or just grasp `block` when `below` is `None`).
    Grasp { block: usize, below: Option<usize> },
    /// `block` separated from the block below it.
    Pull { block: usize },
    /// `block` alone on its plate.
    Place { block: usize },
}

/// The privileged world state.
#[derive(Debug, Clone, PartialEq)]
pub struct BlockWorld {
    /// The two arms, left then right.
    pub arms: [Arm; 2],
    /// Colour index of each block.
    pub colors: Vec<usize>,
    /// Rigid groups (every block is in exactly one).
    pub groups: Vec<Group>,
    /// Plate centre per colour index (only colours in use have plates).
    pub plates: Vec<Option<V3>>,
    /// Original stacks, bottom first, in the operator's order.
    pub stacks: Vec<Vec<usize>>,
    /// Home position of each stack (centre of its bottom block).
    pub homes: Vec<V3>,
    plan: Vec<Sub>,
    stage: usize,
    error: Option<(ErrKind, usize)>,
    steps: usize,
    success: bool,
}

/// Most blocks per stack (the layout draws 2 or 3).
pub const MAX_STACK_HEIGHT: usize = 3;

/// Per-block fields of block-disassembly's `observation.environment_state`.
pub const ENV_STATE_BLOCK_FIELDS: [&str; 8] = [
    "present",
    "x_mm",
    "y_mm",
    "z_mm",
    "plate_x_mm",
    "plate_y_mm",
    "held_left",
    "held_right",
];

/// Names of the `observation.environment_state` dimensions for `slots` block slots:
/// [`ENV_STATE_BLOCK_FIELDS`] per slot, slots in stack order (bottom first), unused slots zero.
pub fn env_state_names(slots: usize) -> Vec<String> {
    (0..slots)
        .flat_map(|k| {
            ENV_STATE_BLOCK_FIELDS
                .iter()
                .map(move |f| format!("block{k}_{f}"))
        })
        .collect()
}

impl BlockWorld {
    /// The object state a low-dimensional policy observes, laid out as
    /// [`env_state_names`]`(slots)`: blocks in the order of the original stacks, bottom first.
    pub fn environment_state(&self, slots: usize) -> Vec<f32> {
        let n = ENV_STATE_BLOCK_FIELDS.len();
        let mut out = vec![0.0; slots * n];
        let order = self.stacks.iter().flat_map(|s| s.iter().copied());
        for (k, b) in order.enumerate().take(slots) {
            let p = self.block_pos(b);
            let plate = self.plates.get(self.colors[b]).copied().flatten();
            let [px, py] = plate.map(|q| [q[0], q[1]]).unwrap_or([0.0, 0.0]);
            let held = |a: usize| {
                if self.arms[a].held == Some(b) {
                    1.0
                } else {
                    0.0
                }
            };
            out[k * n..(k + 1) * n].copy_from_slice(&[
                1.0,
                p[0],
                p[1],
                p[2],
                px,
                py,
                held(0),
                held(1),
            ]);
        }
        out
    }

    /// Index of the group holding `block` and its level in it.
    pub fn group_of(&self, block: usize) -> (usize, usize) {
        for (g, grp) in self.groups.iter().enumerate() {
            if let Some(l) = grp.blocks.iter().position(|&b| b == block) {
                return (g, l);
            }
        }
        (0, 0)
    }
    /// Centre of `block` (mm).
    pub fn block_pos(&self, block: usize) -> V3 {
        let (g, l) = self.group_of(block);
        let b = self.groups[g].base;
        [b[0], b[1], b[2] + l as f32 * BLOCK_MM]
    }
    /// Which arm holds some block of group `g`, with the level held.
    pub fn holders(&self, g: usize) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for (a, arm) in self.arms.iter().enumerate() {
            if let Some(b) = arm.held {
                let (gg, l) = self.group_of(b);
                if gg == g {
                    out.push((a, l));
                }
            }
        }
        out
    }
    /// Whether `block` rests alone on the plate of its colour.
    pub fn placed(&self, block: usize) -> bool {
        let (g, _) = self.group_of(block);
        let grp = &self.groups[g];
        grp.blocks.len() == 1
            && self.holders(g).is_empty()
            && self.on_plate(grp.base) == Some(self.colors[block])
    }
    /// Colour of the plate under `p`, if any.
    pub fn on_plate(&self, p: V3) -> Option<usize> {
        self.plates.iter().enumerate().find_map(|(c, pl)| {
            pl.filter(|pl| {
                (p[0] - pl[0]).abs() <= PLATE_HALF[0] && (p[1] - pl[1]).abs() <= PLATE_HALF[1]
            })
            .map(|_| c)
        })
    }
    /// Whether arm `a` can reach `p`.
    pub fn reaches(a: usize, p: V3) -> bool {
        if a == 0 {
            p[0] <= REACH_MM
        } else {
            p[0] >= -REACH_MM
        }
    }
    /// Current stage (index into the episode's plan).
    pub fn stage(&self) -> usize {
        self.stage
    }
    /// Whether an error is unresolved.
    pub fn in_error(&self) -> bool {
        self.error.is_some()
    }
}

/// The block-disassembly environment.
#[derive(Debug, Clone)]
pub struct BlockEnv {
    cfg: BlockConfig,
    spec: EnvSpec,
    world: BlockWorld,
    rng: ChaCha8Rng,
    raster: Rasterizer,
}

fn stage_names_of(plan: &[Sub], w: &BlockWorld) -> Vec<String> {
    plan.iter()
        .map(|s| {
            let (b, verb) = match *s {
                Sub::Grasp { block, .. } => (block, "grasp"),
                Sub::Pull { block } => (block, "pull apart"),
                Sub::Place { block } => (block, "place"),
            };
            format!("{verb} {}", COLORS[w.colors[b]].0)
        })
        .collect()
}

impl BlockEnv {
    /// A new environment (call [`Env::reset`] before stepping).
    pub fn new(cfg: BlockConfig) -> Self {
        let spec = EnvSpec {
            task: "block-disassembly".into(),
            instruction: "Disassemble the blocks and sort them onto the plates of matching colour."
                .into(),
            robot_type: "valuerl-sim-bimanual".into(),
            fps: cfg.fps,
            action_names: [
                "left_dx_mm",
                "left_dy_mm",
                "left_dz_mm",
                "left_gripper",
                "right_dx_mm",
                "right_dy_mm",
                "right_dz_mm",
                "right_gripper",
            ]
            .map(String::from)
            .to_vec(),
            state_names: [
                "left_x_mm",
                "left_y_mm",
                "left_z_mm",
                "left_gripper_opening",
                "right_x_mm",
                "right_y_mm",
                "right_z_mm",
                "right_gripper_opening",
            ]
            .map(String::from)
            .to_vec(),
            environment_state_names: env_state_names(cfg.max_stacks.max(1) * MAX_STACK_HEIGHT),
            cameras: ["scene", "left_wrist", "right_wrist"]
                .map(String::from)
                .to_vec(),
            image_size: cfg.image_size,
            // The plan depends on the layout (see `Env::episode_stage_names`); the spec lists
            // generic names for the longest plan: 3 + 3 + 2 subgoals per stack of 3.
            stage_names: (0..cfg.max_stacks.max(1) * 8)
                .map(|k| format!("subgoal {k}"))
                .collect(),
            max_steps: cfg.max_steps,
        };
        let mut rng = stream_rng(0);
        let world = Self::layout(&cfg, &mut rng);
        BlockEnv {
            cfg,
            spec,
            world,
            rng,
            raster: Rasterizer::default(),
        }
    }

    /// The privileged world state.
    pub fn world(&self) -> &BlockWorld {
        &self.world
    }

    fn layout(cfg: &BlockConfig, rng: &mut ChaCha8Rng) -> BlockWorld {
        let n_stacks =
            rng.gen_range(cfg.min_stacks.max(1)..=cfg.max_stacks.max(cfg.min_stacks.max(1)));
        let mut homes: Vec<V3> = Vec::new();
        while homes.len() < n_stacks {
            let p = [
                rng.gen_range(-45.0..45.0),
                rng.gen_range(-60.0..170.0),
                HALF,
            ];
            if homes.iter().all(|h| dist_xy(*h, p) > 55.0) {
                homes.push(p);
            }
            if homes.len() < n_stacks && rng.gen::<f32>() < 0.001 {
                homes.clear();
            }
        }
        homes.sort_by(|a, b| a[1].total_cmp(&b[1]));
        let mut colors = Vec::new();
        let mut stacks = Vec::new();
        let mut groups = Vec::new();
        for h in &homes {
            let n = rng.gen_range(2..=3);
            let mut s = Vec::new();
            for _ in 0..n {
                s.push(colors.len());
                colors.push(rng.gen_range(0..COLORS.len()));
            }
            groups.push(Group {
                blocks: s.clone(),
                base: *h,
            });
            stacks.push(s);
        }
        let mut used: Vec<usize> = colors.clone();
        used.sort();
        used.dedup();
        used.shuffle(rng);
        let mut plates = vec![None; COLORS.len()];
        let mut placed: Vec<V3> = Vec::new();
        for c in used {
            loop {
                let side = if rng.gen::<bool>() { -1.0 } else { 1.0 };
                let p = [
                    side * rng.gen_range(120.0..250.0),
                    rng.gen_range(-150.0..170.0),
                    PLATE_HALF[2],
                ];
                if placed.iter().all(|q| dist_xy(*q, p) > 85.0) {
                    placed.push(p);
                    plates[c] = Some(p);
                    break;
                }
            }
        }
        let mut plan = Vec::new();
        for s in &stacks {
            for k in (1..s.len()).rev() {
                plan.push(Sub::Grasp {
                    block: s[k],
                    below: Some(s[k - 1]),
                });
                plan.push(Sub::Pull { block: s[k] });
                plan.push(Sub::Place { block: s[k] });
            }
            plan.push(Sub::Grasp {
                block: s[0],
                below: None,
            });
            plan.push(Sub::Place { block: s[0] });
        }
        let arm = |x: f32| Arm {
            pos: [x, -150.0, 120.0],
            grip: 1.0,
            grip_cmd: 1.0,
            held: None,
        };
        BlockWorld {
            arms: [arm(-150.0), arm(150.0)],
            colors,
            groups,
            plates,
            stacks,
            homes,
            plan,
            stage: 0,
            error: None,
            steps: 0,
            success: false,
        }
    }

    /// The scene as boxes, for rendering.
    pub fn primitives(&self) -> Vec<BoxPrim> {
        let w = &self.world;
        let mut p = vec![BoxPrim::aabb(
            [0.0, 0.0, -5.0],
            [320.0, 260.0, 5.0],
            [150, 140, 125],
        )];
        for (c, pl) in w.plates.iter().enumerate() {
            if let Some(pl) = pl {
                let col = COLORS[c].1.map(|v| ((v as u16 + 255) / 2) as u8);
                p.push(BoxPrim::aabb(*pl, PLATE_HALF, col));
            }
        }
        for g in &w.groups {
            for (l, &b) in g.blocks.iter().enumerate() {
                let c = [g.base[0], g.base[1], g.base[2] + l as f32 * BLOCK_MM];
                p.push(BoxPrim::aabb(
                    c,
                    [HALF - 0.5, HALF - 0.5, HALF - 0.5],
                    COLORS[w.colors[b]].1,
                ));
            }
        }
        for arm in &w.arms {
            let open = 6.0 + 14.0 * arm.grip;
            p.push(BoxPrim::aabb(
                [arm.pos[0], arm.pos[1], arm.pos[2] + HALF + 12.0],
                [24.0, 9.0, 6.0],
                [200, 200, 205],
            ));
            for s in [-1.0f32, 1.0] {
                p.push(BoxPrim::aabb(
                    [
                        arm.pos[0] + s * (HALF - 6.0 + open * 0.5),
                        arm.pos[1],
                        arm.pos[2] + 6.0,
                    ],
                    [1.5, 7.0, 14.0],
                    [170, 170, 180],
                ));
            }
        }
        p
    }

    /// The current observation (state, and the three camera views when rendering is on).
    pub fn observe(&mut self) -> Observation {
        let w = &self.world;
        let state = vec![
            w.arms[0].pos[0],
            w.arms[0].pos[1],
            w.arms[0].pos[2],
            w.arms[0].grip,
            w.arms[1].pos[0],
            w.arms[1].pos[1],
            w.arms[1].pos[2],
            w.arms[1].grip,
        ];
        let environment_state = w.environment_state(self.cfg.max_stacks.max(1) * MAX_STACK_HEIGHT);
        let mut images = Vec::new();
        if self.cfg.render {
            let prims = self.primitives();
            let (l, r) = (self.world.arms[0].pos, self.world.arms[1].pos);
            let cams = [
                Camera {
                    eye: [0.0, -480.0, 430.0],
                    target: [0.0, 20.0, 0.0],
                    fov_deg: 58.0,
                },
                Camera {
                    eye: [l[0] - 40.0, l[1] - 80.0, l[2] + 90.0],
                    target: [l[0], l[1] + 20.0, l[2] - 30.0],
                    fov_deg: 65.0,
                },
                Camera {
                    eye: [r[0] + 40.0, r[1] - 80.0, r[2] + 90.0],
                    target: [r[0], r[1] + 20.0, r[2] - 30.0],
                    fov_deg: 65.0,
                },
            ];
            images = self.raster.render_views(&cams, &prims, self.cfg.image_size);
        }
        Observation {
            state,
            environment_state,
            images,
        }
    }

    fn surface(&self, x: f32, y: f32) -> f32 {
        if self.world.on_plate([x, y, 0.0]).is_some() {
            PLATE_TOP
        } else {
            0.0
        }
    }

    fn open_error(&mut self, kind: ErrKind, events: &mut Vec<ErrorEvent>) {
        events.push(ErrorEvent {
            kind: kind.name().into(),
        });
        if self.world.error.is_none() {
            self.world.error = Some((kind, self.world.stage));
        }
    }

    fn tumble(&mut self, g: usize) {
        // A tumbling block lands at a random far place on the table.
        let x = if self.rng.gen::<bool>() {
            self.rng.gen_range(-230.0..-80.0)
        } else {
            self.rng.gen_range(80.0..230.0)
        };
        let y = self.rng.gen_range(-170.0..190.0);
        let z = self.surface(x, y) + HALF;
        self.world.groups[g].base = [x, y, z];
        for arm in self.world.arms.iter_mut() {
            if let Some(b) = arm.held {
                if self.world.groups[g].blocks.contains(&b) {
                    arm.held = None;
                }
            }
        }
    }

    fn move_arm(&mut self, a: usize, d: V3, events: &mut Vec<ErrorEvent>) {
        let w = &self.world;
        let mut p = [
            w.arms[a].pos[0] + d[0],
            (w.arms[a].pos[1] + d[1]).clamp(-200.0, 220.0),
            (w.arms[a].pos[2] + d[2]).clamp(HALF * 0.5, 300.0),
        ];
        p[0] = if a == 0 {
            p[0].clamp(-280.0, REACH_MM)
        } else {
            p[0].clamp(-REACH_MM, 280.0)
        };
        let Some(b) = w.arms[a].held else {
            self.world.arms[a].pos = p;
            return;
        };
        let (g, l) = w.group_of(b);
        let holders = w.holders(g);
        if let Some(&(_, lo)) = holders.iter().find(|(o, _)| *o != a) {
            if l > lo && d[2] > 0.5 {
                // Pull apart: the part from `l` up leaves with this arm.
                let upper: Vec<usize> = self.world.groups[g].blocks.split_off(l);
                let base = self.world.groups[g].base;
                let nb = [base[0], base[1], base[2] + l as f32 * BLOCK_MM];
                self.world.groups.push(Group {
                    blocks: upper,
                    base: nb,
                });
                let ng = self.world.groups.len() - 1;
                if d[2] > SAFE_PULL_MM && chance(&mut self.rng, self.cfg.tumble_rate) {
                    self.tumble(ng);
                    self.world.arms[a].pos = p;
                    self.open_error(ErrKind::Tumble, events);
                    return;
                }
                self.world.groups[ng].base[2] += d[2];
                self.world.arms[a].pos =
                    [self.world.arms[a].pos[0], self.world.arms[a].pos[1], p[2]];
            }
            // Otherwise the other hand holds the group still: this arm cannot move it.
            return;
        }
        // Carry the whole group (press fit), not below the surface.
        let old = self.world.arms[a].pos;
        let grp = &self.world.groups[g];
        let nb = [
            grp.base[0] + (p[0] - old[0]),
            grp.base[1] + (p[1] - old[1]),
            grp.base[2] + (p[2] - old[2]),
        ];
        let floor = self.surface(nb[0], nb[1]) + HALF;
        let lift = (floor - nb[2]).max(0.0);
        self.world.groups[g].base = [nb[0], nb[1], nb[2] + lift];
        self.world.arms[a].pos = [p[0], p[1], p[2] + lift];
    }

    fn grip(&mut self, a: usize, events: &mut Vec<ErrorEvent>) {
        let old = self.world.arms[a].grip;
        let cmd = self.world.arms[a].grip_cmd;
        let new = old + (cmd - old).clamp(-0.34, 0.34);
        self.world.arms[a].grip = new;
        let pos = self.world.arms[a].pos;
        if old >= 0.5 && new < 0.5 && self.world.arms[a].held.is_none() {
            let n = self.world.colors.len();
            let hit = (0..n).find(|&b| {
                let bp = self.world.block_pos(b);
                dist_xy(bp, pos) < 5.0 && (bp[2] - pos[2]).abs() < 6.0
            });
            match hit {
                Some(b) => self.world.arms[a].held = Some(b),
                None => {
                    let near = (0..n).any(|b| dist_xy(self.world.block_pos(b), pos) < 40.0);
                    if near {
                        self.open_error(ErrKind::MissedGrasp(a), events);
                    }
                }
            }
        } else if old < 0.5 && new >= 0.5 {
            if let Some(b) = self.world.arms[a].held.take() {
                let (g, _) = self.world.group_of(b);
                if !self.world.holders(g).is_empty() {
                    return;
                }
                let base = self.world.groups[g].base;
                // It lands on the table, a plate, or on top of another group it overlaps.
                let mut floor = self.surface(base[0], base[1]) + HALF;
                for (k, other) in self.world.groups.iter().enumerate() {
                    if k != g && dist_xy(other.base, base) < BLOCK_MM {
                        floor = floor.max(other.base[2] + other.blocks.len() as f32 * BLOCK_MM);
                    }
                }
                let height = base[2] - floor;
                self.world.groups[g].base[2] = floor;
                if height > 40.0 && chance(&mut self.rng, self.cfg.tumble_rate) {
                    self.tumble(g);
                    self.open_error(ErrKind::Tumble, events);
                    return;
                }
                let grp = &self.world.groups[g];
                if let Some(c) = self.world.on_plate(grp.base) {
                    if grp.blocks.len() > 1 {
                        self.open_error(ErrKind::WholeStack(grp.blocks[0]), events);
                    } else if self.world.colors[grp.blocks[0]] != c {
                        self.open_error(ErrKind::WrongPlate(grp.blocks[0]), events);
                    }
                }
            }
        }
    }

    /// Whether subgoal `s` is achieved, or made moot by later progress (an operator may
    /// work in another order than the plan: a block already separated needs no pull, a
    /// block already on its plate needs nothing).
    fn sub_done(&self, s: Sub) -> bool {
        let w = &self.world;
        let held = |b: usize| w.arms.iter().any(|a| a.held == Some(b));
        let separated = |b: usize| {
            let (g, l) = w.group_of(b);
            let home = w.homes.iter().any(|h| dist_xy(*h, w.groups[g].base) < 3.0);
            l == 0 && (w.groups[g].base[2] > HALF + 5.0 || !home)
        };
        match s {
            Sub::Grasp { block, below } => {
                w.placed(block)
                    || (held(block) && below.is_none_or(held))
                    || (below.is_some() && separated(block))
            }
            Sub::Pull { block } => w.placed(block) || separated(block),
            Sub::Place { block } => w.placed(block),
        }
    }

    fn error_resolved(&self, kind: ErrKind, stage0: usize) -> bool {
        let w = &self.world;
        match kind {
            ErrKind::MissedGrasp(a) => w.arms[a].held.is_some(),
            ErrKind::Tumble => w.stage > stage0,
            ErrKind::WrongPlate(b) | ErrKind::WholeStack(b) => {
                let (g, _) = w.group_of(b);
                !w.holders(g).is_empty() || w.on_plate(w.groups[g].base).is_none()
            }
        }
    }
}

impl Env for BlockEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> (Observation, StepInfo) {
        self.rng = stream_rng(seed);
        self.world = Self::layout(&self.cfg, &mut self.rng);
        let info = self.info(Vec::new());
        (self.observe(), info)
    }

    fn step(&mut self, action: &[f32]) -> StepResult {
        let a = |i: usize| {
            action
                .get(i)
                .copied()
                .filter(|v| v.is_finite())
                .unwrap_or(0.0)
        };
        let mut events = Vec::new();
        for arm in 0..2 {
            let o = arm * 4;
            let d = [a(o), a(o + 1), a(o + 2)].map(|v| v.clamp(-MAX_STEP_MM, MAX_STEP_MM));
            self.world.arms[arm].grip_cmd = action
                .get(o + 3)
                .copied()
                .filter(|v| v.is_finite())
                .unwrap_or(self.world.arms[arm].grip_cmd)
                .clamp(0.0, 1.0);
            self.move_arm(arm, d, &mut events);
            self.grip(arm, &mut events);
        }
        self.world.steps += 1;
        // At most one subgoal per step, so that stage j starts at subgoal boundary j.
        if self.world.stage < self.world.plan.len()
            && self.sub_done(self.world.plan[self.world.stage])
        {
            self.world.stage += 1;
        }
        let all_placed = (0..self.world.colors.len()).all(|b| self.world.placed(b));
        if all_placed {
            self.world.success = true;
            self.world.stage = self.world.plan.len() - 1;
        } else {
            self.world.stage = self.world.stage.min(self.world.plan.len() - 1);
        }
        if let Some((k, s0)) = self.world.error {
            if self.error_resolved(k, s0) {
                self.world.error = None;
            }
        }
        let terminated = self.world.success;
        if terminated {
            self.world.error = None;
        }
        let truncated = !terminated && self.world.steps >= self.cfg.max_steps;
        let info = self.info(events);
        StepResult {
            obs: self.observe(),
            reward: if terminated { 1.0 } else { 0.0 },
            terminated,
            truncated,
            info,
        }
    }

    fn episode_stage_names(&self) -> Vec<String> {
        stage_names_of(&self.world.plan, &self.world)
    }
}

impl BlockEnv {
    fn info(&self, events: Vec<ErrorEvent>) -> StepInfo {
        StepInfo {
            stage: self.world.stage,
            n_stages: self.world.plan.len(),
            error_events: events,
            in_error: self.world.error.is_some(),
            success: self.world.success,
            intervention: false,
        }
    }
}

/// What one arm is doing.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Job {
    Idle,
    /// Grasp this block (then the carry logic takes over).
    Pick(usize),
    /// Hold this block still while the other arm pulls.
    Hold(usize),
    /// Carry this held block (and its group) to its destination.
    Carry(usize),
}

/// A scripted bimanual teleoperator for `block-disassembly`.
#[derive(Debug, Clone)]
pub struct BlockOperator {
    params: ProfileParams,
    rng: ChaCha8Rng,
    noise: [Noise; 2],
    careless: bool,
    wrong_plate: bool,
    last_error_seen: bool,
    reopen: [bool; 2],
    /// Whether the last action was flawed (see [`Agent::suboptimal`]).
    flawed: bool,
}

impl BlockOperator {
    /// An operator with the built-in parameters of `profile`.
    pub fn new(profile: OperatorProfile) -> Self {
        let params = ProfileParams::of(profile);
        let mut rng = stream_rng(0);
        let noise = [Noise::new(params, &mut rng), Noise::new(params, &mut rng)];
        BlockOperator {
            params,
            rng,
            noise,
            careless: false,
            wrong_plate: false,
            last_error_seen: false,
            flawed: false,
            reopen: [false; 2],
        }
    }

    fn goto(&self, arm: &Arm, t: V3, speed: f32, grip: f32) -> [f32; 4] {
        let d = step_towards(arm.pos, t, speed);
        [d[0], d[1], d[2], grip]
    }

    /// Approach block position `g` from above and close on it.
    fn pick(&self, a: usize, arm: &Arm, g: V3) -> [f32; 4] {
        let dr = self.noise[a].drift;
        let g = [g[0] + dr[0] * 3.0, g[1] + dr[1] * 3.0, g[2]];
        let lat = dist_xy(arm.pos, g);
        if arm.grip < 0.5 {
            return [0.0, 0.0, 0.0, 0.0];
        }
        let tol = if self.careless { 9.0 } else { 1.5 };
        if lat > tol {
            let z = if lat > 30.0 { g[2] + 70.0 } else { g[2] + 35.0 };
            let z = if arm.pos[2] < g[2] + 25.0 && lat > 10.0 {
                arm.pos[2] + 12.0
            } else {
                z
            };
            let sp = if lat < 20.0 {
                5.0
            } else {
                self.params.speed_mm
            };
            return self.goto(arm, [g[0], g[1], z], sp, 1.0);
        }
        if (arm.pos[2] - g[2]).abs() > 1.0 {
            return self.goto(arm, g, 8.0, 1.0);
        }
        [0.0, 0.0, 0.0, 0.0]
    }

    fn destination(&self, w: &BlockWorld, a: usize, b: usize) -> V3 {
        let (g, _) = w.group_of(b);
        if w.groups[g].blocks.len() > 1 && !self.careless {
            // A whole stack: put it back where it came from.
            let s = w.stacks.iter().position(|s| s.contains(&b)).unwrap_or(0);
            return w.homes[s];
        }
        let c = w.colors[b];
        let plate = if self.wrong_plate {
            w.plates
                .iter()
                .enumerate()
                .find(|(k, p)| *k != c && p.is_some_and(|p| BlockWorld::reaches(a, p)))
                .and_then(|(_, p)| *p)
        } else {
            None
        };
        match plate.or(w.plates[c]) {
            Some(p) if BlockWorld::reaches(a, p) => [p[0], p[1], PLATE_TOP + HALF],
            _ => [
                HANDOVER[0] + if a == 0 { 20.0 } else { -20.0 },
                HANDOVER[1],
                HALF,
            ],
        }
    }

    fn plan_jobs(&self, w: &BlockWorld) -> [Job; 2] {
        let mut jobs = [Job::Idle, Job::Idle];
        let at_home = |g: usize| w.homes.iter().any(|h| dist_xy(*h, w.groups[g].base) < 3.0);
        // An arm that carries something keeps carrying it.
        for (a, arm) in w.arms.iter().enumerate() {
            if let Some(b) = arm.held {
                let (g, _) = w.group_of(b);
                if !at_home(g) || w.groups[g].blocks.len() == 1 {
                    jobs[a] = Job::Carry(b);
                }
            }
        }
        // Loose single blocks not on their plate, and whole stacks away from home, first.
        for b in 0..w.colors.len() {
            let (g, l) = w.group_of(b);
            let grp = &w.groups[g];
            if w.placed(b) || !w.holders(g).is_empty() || at_home(g) || l != 0 {
                continue;
            }
            let plate_side = w.plates[w.colors[b]].map(|p| p[0]).unwrap_or(0.0);
            let pref = if plate_side < 0.0 && grp.blocks.len() == 1 {
                0
            } else {
                1
            };
            let plate = w.plates[w.colors[b]].unwrap_or([0.0; 3]);
            for a in [pref, 1 - pref] {
                // Only move it if this arm can finish the job or the other arm cannot reach it.
                let useful = grp.blocks.len() > 1
                    || BlockWorld::reaches(a, plate)
                    || !BlockWorld::reaches(1 - a, grp.base);
                if jobs[a] == Job::Idle && useful && BlockWorld::reaches(a, grp.base) {
                    jobs[a] = Job::Pick(b);
                    break;
                }
            }
        }
        if jobs != [Job::Idle, Job::Idle] {
            return jobs;
        }
        // The next stack at home: hold the block below the top, grasp the top.
        for (s, stack) in w.stacks.iter().enumerate() {
            let (g, _) = w.group_of(stack[0]);
            let grp = &w.groups[g];
            if dist_xy(grp.base, w.homes[s]) > 3.0 {
                continue;
            }
            if grp.blocks.len() == 1 {
                let b = grp.blocks[0];
                let pref = if w.plates[w.colors[b]].map(|p| p[0]).unwrap_or(0.0) < 0.0 {
                    0
                } else {
                    1
                };
                jobs[pref] = Job::Pick(b);
            } else {
                let n = grp.blocks.len();
                jobs[1] = Job::Pick(grp.blocks[n - 1]);
                if !self.careless {
                    jobs[0] = Job::Hold(grp.blocks[n - 2]);
                }
            }
            break;
        }
        jobs
    }

    fn decide(&mut self, w: &BlockWorld) -> Option<Vec<f32>> {
        if w.in_error() && !self.last_error_seen {
            self.last_error_seen = true;
            for n in self.noise.iter_mut() {
                n.resample(&mut self.rng);
            }
            if chance(&mut self.rng, self.params.give_up_rate) {
                return None;
            }
        }
        if !w.in_error() {
            self.last_error_seen = false;
        }
        let jobs = self.plan_jobs(w);
        let mut out = vec![0.0f32; 8];
        for a in 0..2 {
            let arm = &w.arms[a];
            let cmd: [f32; 4] = if self.reopen[a] {
                if arm.grip > 0.95 {
                    self.reopen[a] = false;
                }
                [0.0, 0.0, 6.0, 1.0]
            } else if arm.grip < 0.05 && arm.held.is_none() {
                self.reopen[a] = true;
                [0.0, 0.0, 0.0, 1.0]
            } else if let Some(b) = arm.held {
                let (g, l) = w.group_of(b);
                let other = w.holders(g).iter().any(|(o, _)| *o != a);
                match jobs[a] {
                    Job::Hold(h) if h == b => [0.0, 0.0, 0.0, 0.0],
                    Job::Pick(p) if p == b && other && l > 0 => {
                        // Pull apart: lift while the other hand holds.
                        let pull = if self.careless || self.params.speed_mm > 13.0 {
                            8.0
                        } else {
                            4.0
                        };
                        [0.0, 0.0, pull, 0.0]
                    }
                    Job::Pick(p) if p == b && !other && l > 0 && !self.careless => {
                        [0.0, 0.0, 0.0, 0.0]
                    }
                    Job::Carry(_) | Job::Pick(_) if Some(b) == jobs[a].block() => {
                        self.carry(w, a, b)
                    }
                    // Holding something that is no longer the job: let go.
                    _ => [0.0, 0.0, 0.0, 1.0],
                }
            } else {
                match jobs[a] {
                    Job::Pick(b) | Job::Hold(b) => {
                        // The puller waits until the holder holds.
                        let wait = matches!(jobs[a], Job::Pick(_))
                            && matches!(jobs[1 - a], Job::Hold(h) if w.arms[1 - a].held != Some(h));
                        let c = self.pick(a, arm, w.block_pos(b));
                        if wait && c[3] < 0.5 {
                            [0.0, 0.0, 0.0, 1.0]
                        } else {
                            c
                        }
                    }
                    Job::Carry(_) | Job::Idle => {
                        // Out of the way, above the own side.
                        let home = if a == 0 {
                            [-150.0, -150.0, 120.0]
                        } else {
                            [150.0, -150.0, 120.0]
                        };
                        self.goto(arm, home, self.params.speed_mm, 1.0)
                    }
                }
            };
            out[a * 4..a * 4 + 4].copy_from_slice(&cmd);
        }
        Some(out)
    }

    /// Carry the group of held block `b` to its destination and put it down.
    fn carry(&self, w: &BlockWorld, a: usize, b: usize) -> [f32; 4] {
        let arm = &w.arms[a];
        let (g, _) = w.group_of(b);
        let dest = self.destination(w, a, b);
        let base = w.groups[g].base;
        let lat = dist_xy(base, dest);
        if lat > 2.0 {
            let z = if lat > 25.0 {
                dest[2] + 70.0
            } else {
                dest[2] + 20.0
            };
            let z = if lat > 25.0 && base[2] < dest[2] + 40.0 {
                base[2] + 12.0
            } else {
                z
            };
            let sp = if lat < 25.0 {
                5.0
            } else {
                self.params.speed_mm
            };
            let t = [
                arm.pos[0] + (dest[0] - base[0]),
                arm.pos[1] + (dest[1] - base[1]),
                arm.pos[2] + (z - base[2]),
            ];
            self.goto(arm, t, sp, 0.0)
        } else if base[2] > dest[2] + 1.5 {
            let t = [arm.pos[0], arm.pos[1], arm.pos[2] - (base[2] - dest[2])];
            self.goto(arm, t, 6.0, 0.0)
        } else {
            [0.0, 0.0, 0.0, 1.0]
        }
    }
}

impl Job {
    fn block(self) -> Option<usize> {
        match self {
            Job::Idle => None,
            Job::Pick(b) | Job::Hold(b) | Job::Carry(b) => Some(b),
        }
    }
}

impl Agent<BlockEnv> for BlockOperator {
    fn reset(&mut self, seed: u64) {
        self.rng = stream_rng(seed);
        self.noise = [
            Noise::new(self.params, &mut self.rng),
            Noise::new(self.params, &mut self.rng),
        ];
        self.careless = false;
        self.wrong_plate = false;
        self.last_error_seen = false;
        self.reopen = [false; 2];
        self.flawed = false;
    }

    fn act(&mut self, env: &BlockEnv, _obs: &Observation, _info: &StepInfo) -> Option<ActionChunk> {
        let w = env.world();
        if self.noise[0].paused(&mut self.rng) {
            self.flawed = true;
            return Some(ActionChunk {
                actions: vec![vec![
                    0.0,
                    0.0,
                    0.0,
                    w.arms[0].grip_cmd,
                    0.0,
                    0.0,
                    0.0,
                    w.arms[1].grip_cmd,
                ]],
            });
        }
        for n in self.noise.iter_mut() {
            n.advance(&mut self.rng);
        }
        // Mistakes are decided when a new subgoal starts.
        if w.arms.iter().all(|a| a.held.is_none()) && w.arms.iter().all(|a| a.grip > 0.95) {
            self.careless = chance(&mut self.rng, self.params.rush_rate / 6.0);
            self.wrong_plate = chance(&mut self.rng, self.params.misplace_rate / 6.0);
        }
        self.flawed = self.careless || self.wrong_plate;
        let a = self.decide(w)?;
        Some(ActionChunk { actions: vec![a] })
    }

    /// A hesitation pause, or an action while a careless or wrong-plate subgoal is under way.
    fn suboptimal(&self) -> bool {
        self.flawed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layout_has_plates_for_every_colour_and_a_full_plan() {
        let mut env = BlockEnv::new(BlockConfig {
            render: false,
            ..Default::default()
        });
        for seed in 0..50 {
            env.reset(seed);
            let w = env.world();
            assert!((2..=4).contains(&w.stacks.len()));
            for &c in &w.colors {
                assert!(w.plates[c].is_some());
            }
            let blocks = w.colors.len();
            // Per stack of n: 3 (n - 1) + 2 subgoals.
            let expect: usize = w.stacks.iter().map(|s| 3 * (s.len() - 1) + 2).sum();
            assert_eq!(env.episode_stage_names().len(), expect);
            assert!(blocks >= 4);
        }
    }
}
