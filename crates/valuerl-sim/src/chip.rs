//! `chip-insertion`: grasp a PCB, adjust it into the fixture (its socket faces the table until
//! then, so the slot is only visible after adjustment), grasp a chip, align it coarsely then
//! finely over the slot and insert it, then release it.
//!
//! Units: millimetres and degrees; one step is one control period (10 Hz by default).
//!
//! Action (6): `[dx_mm, dy_mm, dz_mm, dyaw_deg, dtilt_deg, gripper]`, end-effector deltas
//! clipped to ±[`MAX_STEP_MM`] and ±[`MAX_YAW_DEG`] / ±[`MAX_TILT_DEG`] per step; `gripper`
//! is the commanded opening in `[0, 1]` (below 0.5 closes).
//! State (6): `[ee_x_mm, ee_y_mm, ee_z_mm, ee_yaw_deg, ee_tilt_deg, gripper_opening]`.
//!
//! Contact is projection-based: when a held chip reaches the socket rim, the chip's cross
//! section projected on the slot decides whether it enters ([`insertion_outcome`]); otherwise
//! the arm is stopped on the rim (a jam) or the chip wedges between the guides. A chip resting
//! on the rim sits only [`SLOT_DEPTH_MM`] higher than an inserted one, so single frames are
//! ambiguous and the history (did it go down, did it stop?) matters.

use crate::math::{dist_xy, rot_z, step_towards, sub, wrap_deg, V3};
use crate::profile::{chance, gauss, Noise, ProfileParams};
use crate::render::{BoxPrim, Camera, Rasterizer};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use valuerl_core::rng::stream_rng;
use valuerl_core::{
    ActionChunk, Agent, Env, EnvSpec, ErrorEvent, Observation, OperatorProfile, StepInfo,
    StepResult,
};

/// Chip width along x (mm).
pub const CHIP_W_MM: f32 = 12.0;
/// Chip thickness along y (mm).
pub const CHIP_T_MM: f32 = 4.0;
/// Chip length along z (mm); the socket's guides run this whole length.
pub const CHIP_L_MM: f32 = 20.0;
/// Depth of the slot below the rim (mm).
pub const SLOT_DEPTH_MM: f32 = 8.0;
/// Height of the grasp point below the chip's top (mm).
const GRASP_BELOW_TOP_MM: f32 = 5.0;
/// Largest end-effector translation per step (mm).
pub const MAX_STEP_MM: f32 = 15.0;
/// Largest yaw change per step (degrees).
pub const MAX_YAW_DEG: f32 = 10.0;
/// Largest tilt change per step (degrees).
pub const MAX_TILT_DEG: f32 = 2.0;
const FIXTURE: V3 = [80.0, 0.0, 10.0];
const FIXTURE_HALF: V3 = [50.0, 35.0, 10.0];
const FIXTURE_TOP: f32 = 20.0;
const PCB_HALF: V3 = [45.0, 30.0, 1.5];
/// Socket centre relative to the mounted PCB's centre.
const SOCKET_OFFSET: [f32; 2] = [15.0, 0.0];
const SOCKET_HALF: V3 = [12.0, 7.0, 5.0];
const RIM_Z: f32 = FIXTURE_TOP + 2.0 * PCB_HALF[2] + 2.0 * SOCKET_HALF[2];
const FLOOR_Z: f32 = RIM_Z - SLOT_DEPTH_MM;

/// Stage names of `chip-insertion`, in order.
pub const STAGES: [&str; 7] = [
    "grasp PCB",
    "adjust PCB pose",
    "grasp chip",
    "coarse align",
    "fine align",
    "insert",
    "release",
];

/// Configuration of the chip-insertion simulation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ChipConfig {
    /// Total lateral clearance between chip and slot, per axis (mm); the paper's task has at most 1 mm.
    pub clearance_mm: f32,
    /// Camera image size in pixels (64, 96 or 128).
    pub image_size: u32,
    /// Render camera views (off for fast simulation).
    pub render: bool,
    /// Control rate (Hz).
    pub fps: u32,
    /// Time limit (steps).
    pub max_steps: usize,
    /// Probability per step of the chip slipping in the grasp, per mm/step of speed above 10 mm/step.
    pub slip_rate: f32,
    /// Probability per step of dropping a held object, per mm/step of speed above 11 mm/step.
    pub drop_rate: f32,
    /// Velocity tracking error of the arm: each step's executed translation and yaw change are
    /// the commanded ones times `1 + actuation_noise * N(0, 1)` per axis (tilt and gripper are
    /// exact). Proportional, so fine motions stay precise while fast ones scatter, as a real
    /// arm tracks a space-mouse; 0 executes commands exactly.
    pub actuation_noise: f32,
}

impl Default for ChipConfig {
    fn default() -> Self {
        ChipConfig {
            clearance_mm: 0.8,
            image_size: 64,
            render: true,
            fps: 10,
            max_steps: 600,
            slip_rate: 0.004,
            drop_rate: 0.003,
            actuation_noise: 0.1,
        }
    }
}

/// What happens when a chip is lowered onto the slot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum InsertOutcome {
    /// The chip slides into the slot.
    Inserted,
    /// The chip's edge lands on the rim and stays there.
    JamOnRim,
    /// The chip starts to enter but its tilted cross-section wedges between the guides.
    Wedged,
}

/// The insertion truth table. With lateral offsets `dx`, `dy` of the chip's centre from the
/// slot's centre (mm), tilt `tilt` about y (degrees), yaw error `yaw` (degrees) and total
/// clearance `c` (slot = chip + `c` per axis):
/// - if `|dx| > c/2`, `|dy| > c/2` or `|yaw| > 2°`, an edge lands on the rim: [`InsertOutcome::JamOnRim`];
/// - else if the tilted cross-section, projected on x, `W cos θ + L sin |θ|`, plus `2|dx|`
///   exceeds the slot width `W + c`: [`InsertOutcome::Wedged`] (about 2.3° at zero offset);
/// - else [`InsertOutcome::Inserted`].
pub fn insertion_outcome(
    dx: f32,
    dy: f32,
    tilt_deg: f32,
    yaw_deg: f32,
    clearance_mm: f32,
) -> InsertOutcome {
    let gap = clearance_mm / 2.0;
    if dx.abs() > gap || dy.abs() > gap || yaw_deg.abs() > 2.0 {
        return InsertOutcome::JamOnRim;
    }
    let th = tilt_deg.abs().to_radians();
    let extent = CHIP_W_MM * th.cos() + CHIP_L_MM * th.sin();
    if 2.0 * dx.abs() + extent > CHIP_W_MM + clearance_mm {
        InsertOutcome::Wedged
    } else {
        InsertOutcome::Inserted
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum PcbState {
    Loose,
    Held { off: V3, dyaw: f32 },
    Mounted,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum ChipState {
    Loose,
    Held {
        off: [f32; 2],
        tilt_off: f32,
    },
    /// Released on the rim (not inserted).
    OnRim,
    /// Released in the slot (inserted).
    Inserted,
}

/// Which error is unresolved, and what resolves it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ErrKind {
    MissedGrasp,
    MisplacedPcb,
    JamOnRim,
    Wedged,
    Slip,
    Drop,
}

impl ErrKind {
    fn name(self) -> &'static str {
        match self {
            ErrKind::MissedGrasp => "missed-grasp",
            ErrKind::MisplacedPcb => "adjust-error",
            ErrKind::JamOnRim => "jam-on-rim",
            ErrKind::Wedged => "wedged",
            ErrKind::Slip => "slip",
            ErrKind::Drop => "drop",
        }
    }
}

/// The full world state (privileged: a human operator sees it, a policy sees only images and
/// proprioception).
#[derive(Debug, Clone, PartialEq)]
pub struct ChipWorld {
    /// End-effector grasp point (mm).
    pub ee: V3,
    /// End-effector yaw (degrees).
    pub yaw: f32,
    /// End-effector tilt about y (degrees).
    pub tilt: f32,
    /// Gripper opening in `[0, 1]`.
    pub grip: f32,
    grip_cmd: f32,
    /// PCB centre (mm).
    pub pcb: V3,
    /// PCB yaw (degrees); the fixture accepts it at 0 ± 4°.
    pub pcb_yaw: f32,
    pcb_state: PcbState,
    /// Chip centre (mm).
    pub chip: V3,
    /// Chip tilt about y (degrees).
    pub chip_tilt: f32,
    chip_state: ChipState,
    /// Chip seated in the slot while still held.
    seated: bool,
    /// The chip is blocked on the rim (jam) or in the guides (wedge) while held.
    blocked: Option<InsertOutcome>,
    error: Option<(ErrKind, usize)>,
    stage: usize,
    max_stage: usize,
    steps: usize,
    success: bool,
}

impl ChipWorld {
    /// Whether the PCB is in the fixture (slot visible).
    pub fn pcb_mounted(&self) -> bool {
        self.pcb_state == PcbState::Mounted
    }
    /// Whether the PCB is held.
    pub fn pcb_held(&self) -> bool {
        matches!(self.pcb_state, PcbState::Held { .. })
    }
    /// Whether the chip is held.
    pub fn chip_held(&self) -> bool {
        matches!(self.chip_state, ChipState::Held { .. })
    }
    /// Whether the chip is fully in the slot (held or released).
    pub fn chip_seated(&self) -> bool {
        self.seated || self.chip_state == ChipState::Inserted
    }
    /// The slot centre at rim height (mm).
    pub fn slot(&self) -> V3 {
        [
            FIXTURE[0] + SOCKET_OFFSET[0],
            FIXTURE[1] + SOCKET_OFFSET[1],
            RIM_Z,
        ]
    }
    /// Rim height (mm).
    pub fn rim_z(&self) -> f32 {
        RIM_Z
    }
    /// Chip bottom height (mm).
    pub fn chip_bottom(&self) -> f32 {
        self.chip[2] - CHIP_L_MM / 2.0
    }
    /// Chip top height (mm).
    pub fn chip_top(&self) -> f32 {
        self.chip[2] + CHIP_L_MM / 2.0
    }
    /// Fixture centre on its top surface (mm).
    pub fn fixture_top(&self) -> V3 {
        [FIXTURE[0], FIXTURE[1], FIXTURE_TOP]
    }
    /// PCB top surface height (mm).
    pub fn pcb_top(&self) -> f32 {
        self.pcb[2] + PCB_HALF[2]
    }
    /// PCB centre offset from the end-effector while held (world frame).
    pub fn pcb_offset(&self) -> Option<V3> {
        match self.pcb_state {
            PcbState::Held { off, .. } => Some(rot_z(off, self.yaw)),
            _ => None,
        }
    }
    /// Whether the current attempt is blocked on the rim or in the guides.
    pub fn blocked(&self) -> Option<InsertOutcome> {
        self.blocked
    }
    /// Current stage index into [`STAGES`].
    pub fn stage(&self) -> usize {
        self.stage
    }
    /// Whether an error is unresolved.
    pub fn in_error(&self) -> bool {
        self.error.is_some()
    }
    /// The object state a low-dimensional policy observes, laid out as [`ENV_STATE_NAMES`].
    pub fn environment_state(&self) -> Vec<f32> {
        let flag = |b: bool| if b { 1.0 } else { 0.0 };
        vec![
            self.pcb[0],
            self.pcb[1],
            self.pcb[2],
            self.pcb_yaw,
            flag(self.pcb_held()),
            flag(self.pcb_mounted()),
            self.chip[0],
            self.chip[1],
            self.chip[2],
            self.chip_tilt,
            flag(self.chip_held()),
            flag(self.chip_seated()),
            self.pcb[0] - self.ee[0],
            self.pcb[1] - self.ee[1],
            self.pcb[2] - self.ee[2],
            self.chip[0] - self.ee[0],
            self.chip[1] - self.ee[1],
            self.chip[2] - self.ee[2],
            self.slot()[0] - self.ee[0],
            self.slot()[1] - self.ee[1],
            self.slot()[2] - self.ee[2],
            wrap_deg(self.pcb_yaw - self.yaw),
            self.pcb[0] - FIXTURE[0],
            self.pcb[1] - FIXTURE[1],
            self.chip[0] - self.slot()[0],
            self.chip[1] - self.slot()[1],
            self.chip_bottom() - RIM_Z,
            near(self.pcb[0] - self.ee[0]),
            near(self.pcb[1] - self.ee[1]),
            near(self.chip[0] - self.ee[0]),
            near(self.chip[1] - self.ee[1]),
            near(self.pcb[0] - FIXTURE[0]),
            near(self.pcb[1] - FIXTURE[1]),
            near(self.chip[0] - self.slot()[0]),
            near(self.chip[1] - self.slot()[1]),
            near(self.pcb_yaw),
            near(wrap_deg(self.pcb_yaw - self.yaw)),
            near(self.chip_tilt),
        ]
    }
}

/// Layout of chip-insertion's `observation.environment_state`: object poses and contact flags,
/// then the PCB, chip and slot positions relative to the end effector (as robomimic's
/// `object` observations carry relative poses), then the goal errors: the PCB relative to the
/// fixture, the chip relative to the slot and the chip's bottom above the rim, then the
/// errors that fine motions correct, clipped to [`NEAR_MM`] millimetres or degrees (so that,
/// after z-scoring, a millimetre or a degree near the goal is not drowned by the workspace's
/// scale).
pub const ENV_STATE_NAMES: [&str; 38] = [
    "pcb_x_mm",
    "pcb_y_mm",
    "pcb_z_mm",
    "pcb_yaw_deg",
    "pcb_held",
    "pcb_mounted",
    "chip_x_mm",
    "chip_y_mm",
    "chip_z_mm",
    "chip_tilt_deg",
    "chip_held",
    "chip_seated",
    "pcb_rel_x_mm",
    "pcb_rel_y_mm",
    "pcb_rel_z_mm",
    "chip_rel_x_mm",
    "chip_rel_y_mm",
    "chip_rel_z_mm",
    "slot_rel_x_mm",
    "slot_rel_y_mm",
    "slot_rel_z_mm",
    "pcb_rel_yaw_deg",
    "pcb_to_fixture_x_mm",
    "pcb_to_fixture_y_mm",
    "chip_to_slot_x_mm",
    "chip_to_slot_y_mm",
    "chip_above_rim_mm",
    "pcb_rel_x_near_mm",
    "pcb_rel_y_near_mm",
    "chip_rel_x_near_mm",
    "chip_rel_y_near_mm",
    "pcb_to_fixture_x_near_mm",
    "pcb_to_fixture_y_near_mm",
    "chip_to_slot_x_near_mm",
    "chip_to_slot_y_near_mm",
    "pcb_yaw_near_deg",
    "pcb_rel_yaw_near_deg",
    "chip_tilt_near_deg",
];

/// Range (mm or degrees) of the clipped near-goal features of [`ENV_STATE_NAMES`].
pub const NEAR_MM: f32 = 10.0;

fn near(d: f32) -> f32 {
    d.clamp(-NEAR_MM, NEAR_MM)
}

/// The chip-insertion environment.
#[derive(Debug, Clone)]
pub struct ChipEnv {
    cfg: ChipConfig,
    spec: EnvSpec,
    world: ChipWorld,
    rng: ChaCha8Rng,
    raster: Rasterizer,
}

impl ChipEnv {
    /// A new environment (call [`Env::reset`] before stepping).
    pub fn new(cfg: ChipConfig) -> Self {
        let spec = EnvSpec {
            task: "chip-insertion".into(),
            instruction: "Insert the chip into the slot of the PCB.".into(),
            robot_type: "valuerl-sim-single-arm".into(),
            fps: cfg.fps,
            action_names: [
                "dx_mm",
                "dy_mm",
                "dz_mm",
                "dyaw_deg",
                "dtilt_deg",
                "gripper",
            ]
            .map(String::from)
            .to_vec(),
            state_names: [
                "ee_x_mm",
                "ee_y_mm",
                "ee_z_mm",
                "ee_yaw_deg",
                "ee_tilt_deg",
                "gripper_opening",
            ]
            .map(String::from)
            .to_vec(),
            environment_state_names: ENV_STATE_NAMES.map(String::from).to_vec(),
            cameras: ["scene", "wrist", "closeup"].map(String::from).to_vec(),
            image_size: cfg.image_size,
            stage_names: STAGES.map(String::from).to_vec(),
            max_steps: cfg.max_steps,
        };
        let world = Self::layout(&mut stream_rng(0));
        ChipEnv {
            cfg,
            spec,
            world,
            rng: stream_rng(0),
            raster: Rasterizer::default(),
        }
    }

    /// The privileged world state.
    pub fn world(&self) -> &ChipWorld {
        &self.world
    }

    /// The configuration.
    pub fn config(&self) -> &ChipConfig {
        &self.cfg
    }

    fn layout(rng: &mut ChaCha8Rng) -> ChipWorld {
        let pcb = [
            rng.gen_range(-200.0..-90.0),
            rng.gen_range(-110.0..60.0),
            PCB_HALF[2],
        ];
        let chip = [
            rng.gen_range(-40.0..30.0),
            rng.gen_range(90.0..150.0),
            CHIP_L_MM / 2.0,
        ];
        ChipWorld {
            ee: [
                rng.gen_range(-30.0..30.0),
                rng.gen_range(-120.0..-80.0),
                120.0,
            ],
            yaw: 0.0,
            tilt: 0.0,
            grip: 1.0,
            grip_cmd: 1.0,
            pcb,
            pcb_yaw: rng.gen_range(-60.0..60.0),
            pcb_state: PcbState::Loose,
            chip,
            chip_tilt: 0.0,
            chip_state: ChipState::Loose,
            seated: false,
            blocked: None,
            error: None,
            stage: 0,
            max_stage: 0,
            steps: 0,
            success: false,
        }
    }

    /// The current observation (state, and the three camera views when rendering is on).
    pub fn observe(&mut self) -> Observation {
        let w = &self.world;
        let state = vec![w.ee[0], w.ee[1], w.ee[2], w.yaw, w.tilt, w.grip];
        let environment_state = w.environment_state();
        let mut images = Vec::new();
        if self.cfg.render {
            let prims = self.primitives();
            let ee = self.world.ee;
            let cams = [
                Camera {
                    eye: [-20.0, -420.0, 360.0],
                    target: [-20.0, 10.0, 10.0],
                    fov_deg: 52.0,
                },
                Camera {
                    eye: [ee[0], ee[1] - 70.0, ee[2] + 60.0],
                    target: [ee[0], ee[1], ee[2] - 25.0],
                    fov_deg: 60.0,
                },
                Camera {
                    eye: [95.0, -85.0, 75.0],
                    target: [95.0, 0.0, 32.0],
                    fov_deg: 34.0,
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

    /// The scene as boxes, for rendering.
    pub fn primitives(&self) -> Vec<BoxPrim> {
        let w = &self.world;
        let mut p = Vec::with_capacity(12);
        p.push(BoxPrim::aabb(
            [0.0, 0.0, -5.0],
            [300.0, 240.0, 5.0],
            [150, 140, 125],
        ));
        p.push(BoxPrim::aabb(FIXTURE, FIXTURE_HALF, [40, 60, 120]));
        p.push(BoxPrim {
            center: w.pcb,
            half: PCB_HALF,
            yaw_deg: w.pcb_yaw,
            tilt_deg: 0.0,
            color: [30, 130, 60],
        });
        if w.pcb_mounted() {
            let s = w.slot();
            p.push(BoxPrim::aabb(
                [s[0], s[1], RIM_Z - SOCKET_HALF[2]],
                SOCKET_HALF,
                [70, 70, 75],
            ));
            let open = (CHIP_W_MM + self.cfg.clearance_mm) / 2.0;
            p.push(BoxPrim::aabb(
                [s[0], s[1], RIM_Z + 0.05],
                [open, (CHIP_T_MM + self.cfg.clearance_mm) / 2.0, 0.05],
                [10, 10, 10],
            ));
        } else {
            // The socket faces the table: only a silk-screen marking shows on the back.
            let c = rot_z([SOCKET_OFFSET[0], SOCKET_OFFSET[1], 0.0], w.pcb_yaw);
            p.push(BoxPrim {
                center: [
                    w.pcb[0] + c[0],
                    w.pcb[1] + c[1],
                    w.pcb[2] + PCB_HALF[2] + 0.1,
                ],
                half: [6.0, 6.0, 0.1],
                yaw_deg: w.pcb_yaw,
                tilt_deg: 0.0,
                color: [220, 220, 210],
            });
        }
        p.push(BoxPrim {
            center: w.chip,
            half: [CHIP_W_MM / 2.0, CHIP_T_MM / 2.0, CHIP_L_MM / 2.0],
            yaw_deg: 0.0,
            tilt_deg: w.chip_tilt,
            color: [210, 175, 40],
        });
        // Gripper: palm and two fingers opening along x of the end-effector frame.
        let open = 4.0 + 14.0 * w.grip;
        let palm = [w.ee[0], w.ee[1], w.ee[2] + 22.0];
        p.push(BoxPrim {
            center: palm,
            half: [22.0, 8.0, 6.0],
            yaw_deg: w.yaw,
            tilt_deg: w.tilt,
            color: [200, 200, 205],
        });
        for s in [-1.0f32, 1.0] {
            let o = rot_z([s * open, 0.0, 0.0], w.yaw);
            p.push(BoxPrim {
                center: [w.ee[0] + o[0], w.ee[1] + o[1], w.ee[2] + 6.0],
                half: [1.5, 6.0, 12.0],
                yaw_deg: w.yaw,
                tilt_deg: w.tilt,
                color: [170, 170, 180],
            });
        }
        p
    }

    /// Height of the highest resting surface under `(x, y)`, the socket's rim included.
    fn surface_z(&self, x: f32, y: f32) -> f32 {
        let w = &self.world;
        let s = w.slot();
        if w.pcb_mounted()
            && (x - s[0]).abs() <= SOCKET_HALF[0]
            && (y - s[1]).abs() <= SOCKET_HALF[1]
        {
            return RIM_Z;
        }
        self_surface(w, x, y)
    }

    fn open_error(&mut self, kind: ErrKind, events: &mut Vec<ErrorEvent>) {
        events.push(ErrorEvent {
            kind: kind.name().into(),
        });
        let stage = self.world.max_stage;
        self.world.error = Some((kind, stage));
    }

    fn drop_chip(&mut self, tumble_mm: f32) {
        let (dx, dy) = (
            gauss(&mut self.rng) * tumble_mm,
            gauss(&mut self.rng) * tumble_mm,
        );
        let x = (self.world.chip[0] + dx).clamp(-240.0, 240.0);
        let y = (self.world.chip[1] + dy).clamp(-190.0, 190.0);
        let z = self.surface_z(x, y);
        let w = &mut self.world;
        w.chip = [x, y, z + CHIP_L_MM / 2.0];
        w.chip_tilt = 0.0;
        w.seated = false;
        w.blocked = None;
        let s = w.slot();
        w.chip_state = if (z - RIM_Z).abs() < 1e-3 && dist_xy(w.chip, s) < 8.0 {
            ChipState::OnRim
        } else {
            ChipState::Loose
        };
    }

    fn drop_pcb(&mut self, tumble_mm: f32) {
        let (dx, dy) = (
            gauss(&mut self.rng) * tumble_mm,
            gauss(&mut self.rng) * tumble_mm,
        );
        let x = (self.world.pcb[0] + dx).clamp(-230.0, 230.0);
        let y = (self.world.pcb[1] + dy).clamp(-180.0, 180.0);
        let z = self.surface_z(x, y);
        let w = &mut self.world;
        w.pcb = [x, y, z + PCB_HALF[2]];
        w.pcb_yaw = wrap_deg(w.pcb_yaw + gauss(&mut self.rng) * tumble_mm * 0.2);
        w.pcb_state = PcbState::Loose;
    }

    fn try_grasp(&mut self, events: &mut Vec<ErrorEvent>) {
        let w = &self.world;
        let grasp_pt = [w.chip[0], w.chip[1], w.chip_top() - GRASP_BELOW_TOP_MM];
        let chip_free = !w.chip_held() && w.chip_state != ChipState::Inserted;
        if chip_free
            && dist_xy(w.ee, grasp_pt) < 4.0
            && (w.ee[2] - grasp_pt[2]).abs() < 5.0
            && wrap_deg(w.yaw).abs() < 8.0
        {
            let off = [w.chip[0] - w.ee[0], w.chip[1] - w.ee[1]];
            let tilt_off = w.chip_tilt - w.tilt + gauss(&mut self.rng) * 0.8;
            let w = &mut self.world;
            w.chip_state = ChipState::Held { off, tilt_off };
            w.chip_tilt = w.tilt + tilt_off;
            return;
        }
        let pcb_pt = [w.pcb[0], w.pcb[1], w.pcb_top()];
        if w.pcb_state == PcbState::Loose
            && dist_xy(w.ee, pcb_pt) < 8.0
            && (w.ee[2] - pcb_pt[2]).abs() < 6.0
            && wrap_deg(w.yaw - w.pcb_yaw).abs() < 10.0
        {
            let d = sub(w.pcb, w.ee);
            let off = rot_z(d, -w.yaw);
            let dyaw = wrap_deg(w.pcb_yaw - w.yaw);
            self.world.pcb_state = PcbState::Held { off, dyaw };
            return;
        }
        // Closing on nothing near an object is a missed grasp.
        let near_chip = chip_free && dist_xy(w.ee, grasp_pt) < 30.0 && w.ee[2] < grasp_pt[2] + 25.0;
        let near_pcb = w.pcb_state == PcbState::Loose
            && dist_xy(w.ee, pcb_pt) < 40.0
            && w.ee[2] < pcb_pt[2] + 25.0;
        if (near_chip || near_pcb) && self.world.error.is_none() {
            self.open_error(ErrKind::MissedGrasp, events);
        }
    }

    fn release(&mut self, events: &mut Vec<ErrorEvent>) {
        match self.world.chip_state {
            ChipState::Held { .. } => {
                let w = &mut self.world;
                if w.seated {
                    w.chip_state = ChipState::Inserted;
                    w.seated = false;
                    w.success = true;
                } else if w.blocked.is_some()
                    || (w.chip_bottom() - RIM_Z).abs() < 0.5 && dist_xy(w.chip, w.slot()) < 8.0
                {
                    w.chip_state = ChipState::OnRim;
                    w.blocked = None;
                    w.chip[2] = RIM_Z + CHIP_L_MM / 2.0;
                    if w.error.is_none() {
                        self.open_error(ErrKind::JamOnRim, events);
                    }
                } else {
                    self.drop_chip(0.0);
                }
                return;
            }
            ChipState::Loose | ChipState::OnRim | ChipState::Inserted => {}
        }
        if let PcbState::Held { .. } = self.world.pcb_state {
            let w = &self.world;
            let d = dist_xy(w.pcb, w.fixture_top());
            let low = w.pcb[2] - PCB_HALF[2] - FIXTURE_TOP < 8.0;
            if d < 3.0 && wrap_deg(w.pcb_yaw).abs() < 4.0 && low {
                let w = &mut self.world;
                w.pcb_state = PcbState::Mounted;
                w.pcb = [FIXTURE[0], FIXTURE[1], FIXTURE_TOP + PCB_HALF[2]];
                w.pcb_yaw = 0.0;
            } else {
                self.drop_pcb(0.0);
                if d < 60.0 && self.world.error.is_none() {
                    self.open_error(ErrKind::MisplacedPcb, events);
                }
            }
        }
    }

    /// Move the end effector by `d`, honouring contact, and carry held objects.
    fn move_arm(&mut self, d: V3, dyaw: f32, dtilt: f32, events: &mut Vec<ErrorEvent>) {
        let cl = self.cfg.clearance_mm;
        let w = &mut self.world;
        let in_slot = w.chip_held() && w.chip_bottom() < RIM_Z - 0.01;
        let (mut dx, mut dy) = (d[0], d[1]);
        if in_slot {
            // The slot's guides hold the chip laterally and in rotation.
            dx = 0.0;
            dy = 0.0;
        } else {
            w.yaw = wrap_deg(w.yaw + dyaw);
            w.tilt = (w.tilt + dtilt).clamp(-15.0, 15.0);
        }
        let mut ee = [
            (w.ee[0] + dx).clamp(-250.0, 250.0),
            (w.ee[1] + dy).clamp(-200.0, 200.0),
            (w.ee[2] + d[2]).clamp(2.0, 250.0),
        ];
        // Lowest allowed end-effector height given what it holds and what is below.
        let mut block_event = None;
        match w.chip_state {
            ChipState::Held { off, tilt_off } => {
                let cx = ee[0] + off[0];
                let cy = ee[1] + off[1];
                let tilt = w.tilt + tilt_off;
                let bottom_offset = CHIP_L_MM - GRASP_BELOW_TOP_MM; // ee z - chip bottom
                let s = w.slot();
                let over_socket = w.pcb_state == PcbState::Mounted
                    && (cx - s[0]).abs() < SOCKET_HALF[0] + CHIP_W_MM / 2.0
                    && (cy - s[1]).abs() < SOCKET_HALF[1] + CHIP_T_MM / 2.0;
                let floor;
                if over_socket {
                    let outcome = insertion_outcome(cx - s[0], cy - s[1], tilt, w.yaw, cl);
                    let stop = match outcome {
                        InsertOutcome::Inserted => FLOOR_Z,
                        InsertOutcome::Wedged => RIM_Z - 2.0,
                        InsertOutcome::JamOnRim => RIM_Z,
                    };
                    if ee[2] - bottom_offset <= stop + 1e-3 {
                        if outcome != InsertOutcome::Inserted {
                            if w.blocked.is_none() && d[2] < -0.1 {
                                block_event = Some(outcome);
                            }
                        } else {
                            w.seated = true;
                        }
                    }
                    floor = stop;
                } else {
                    // Resting on whatever is below.
                    floor = self_surface(w, cx, cy);
                }
                ee[2] = ee[2].max(floor + bottom_offset);
                if ee[2] - bottom_offset > FLOOR_Z + 0.5 {
                    w.seated = false;
                }
                w.ee = ee;
                w.chip = [cx, cy, ee[2] - bottom_offset + CHIP_L_MM / 2.0];
                w.chip_tilt = tilt;
                if w.blocked.is_some() && w.chip_bottom() > RIM_Z + 3.0 {
                    w.blocked = None;
                }
            }
            _ => {
                if let PcbState::Held { off, dyaw: pyaw } = w.pcb_state {
                    let o = rot_z(off, w.yaw);
                    let c = [ee[0] + o[0], ee[1] + o[1]];
                    let floor = self_surface_loose_pcb(c[0], c[1]) + PCB_HALF[2];
                    ee[2] = ee[2].max(floor - o[2]);
                    w.ee = ee;
                    w.pcb = [c[0], c[1], ee[2] + o[2]];
                    w.pcb_yaw = wrap_deg(w.yaw + pyaw);
                } else {
                    w.ee = ee;
                }
            }
        }
        if let Some(outcome) = block_event {
            self.world.blocked = Some(outcome);
            let kind = if outcome == InsertOutcome::Wedged {
                ErrKind::Wedged
            } else {
                ErrKind::JamOnRim
            };
            if self.world.error.is_none() {
                self.open_error(kind, events);
            }
        }
    }

    fn compute_stage(&self) -> usize {
        let w = &self.world;
        let s = w.slot();
        let cl = self.cfg.clearance_mm;
        let c0 = w.pcb_held() || w.pcb_mounted();
        let c1 = w.pcb_mounted();
        let c2 = c1 && (w.chip_held() || w.chip_state == ChipState::Inserted);
        let c3 = c2 && dist_xy(w.chip, s) < 5.0 && w.chip_bottom() <= RIM_Z + 25.0;
        let c4 = c3
            && (w.chip_seated()
                || insertion_outcome(w.chip[0] - s[0], w.chip[1] - s[1], w.chip_tilt, w.yaw, cl)
                    == InsertOutcome::Inserted
                    && w.chip_bottom() <= RIM_Z + 10.0);
        let c5 = c4 && w.chip_seated();
        [c0, c1, c2, c3, c4, c5].iter().take_while(|&&c| c).count()
    }

    fn error_resolved(&self, kind: ErrKind, stage_at_start: usize) -> bool {
        let w = &self.world;
        match kind {
            ErrKind::MissedGrasp => {
                w.chip_held() || w.pcb_held() || w.pcb_mounted() && stage_at_start < 2
            }
            ErrKind::MisplacedPcb => w.pcb_mounted(),
            ErrKind::JamOnRim | ErrKind::Wedged => {
                (w.chip_held() && w.blocked.is_none() && w.chip_bottom() > RIM_Z + 3.0)
                    || w.chip_seated()
            }
            ErrKind::Slip => w.stage >= 5 || !w.chip_held(),
            ErrKind::Drop => {
                w.chip_held() && (w.pcb_mounted() || w.pcb_held())
                    || w.pcb_held() && stage_at_start < 2
            }
        }
    }

    fn info(&self, events: Vec<ErrorEvent>) -> StepInfo {
        StepInfo {
            stage: self.world.stage,
            n_stages: STAGES.len(),
            error_events: events,
            in_error: self.world.error.is_some(),
            success: self.world.success,
            intervention: false,
        }
    }
}

/// Height of the table, fixture or mounted PCB under `(x, y)` (the socket is handled by the
/// insertion contact).
fn self_surface(w: &ChipWorld, x: f32, y: f32) -> f32 {
    let mut z = 0.0f32;
    if (x - FIXTURE[0]).abs() <= FIXTURE_HALF[0] && (y - FIXTURE[1]).abs() <= FIXTURE_HALF[1] {
        z = FIXTURE_TOP;
    }
    if w.pcb_mounted()
        && (x - FIXTURE[0]).abs() <= PCB_HALF[0]
        && (y - FIXTURE[1]).abs() <= PCB_HALF[1]
    {
        z = FIXTURE_TOP + 2.0 * PCB_HALF[2];
    }
    z
}

fn self_surface_loose_pcb(x: f32, y: f32) -> f32 {
    if (x - FIXTURE[0]).abs() <= FIXTURE_HALF[0] && (y - FIXTURE[1]).abs() <= FIXTURE_HALF[1] {
        FIXTURE_TOP
    } else {
        0.0
    }
}

impl Env for ChipEnv {
    fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn reset(&mut self, seed: u64) -> (Observation, StepInfo) {
        self.rng = stream_rng(seed);
        self.world = Self::layout(&mut self.rng);
        self.world.stage = self.compute_stage();
        (self.observe(), self.info(Vec::new()))
    }

    fn step(&mut self, action: &[f32]) -> StepResult {
        let a = |i: usize| {
            action
                .get(i)
                .copied()
                .filter(|v| v.is_finite())
                .unwrap_or(0.0)
        };
        let mut d = [a(0), a(1), a(2)].map(|v| v.clamp(-MAX_STEP_MM, MAX_STEP_MM));
        let mut dyaw = a(3).clamp(-MAX_YAW_DEG, MAX_YAW_DEG);
        let k = self.cfg.actuation_noise;
        if k > 0.0 {
            for v in &mut d {
                *v *= 1.0 + k * gauss(&mut self.rng);
            }
            dyaw *= 1.0 + k * gauss(&mut self.rng);
        }
        let dtilt = a(4).clamp(-MAX_TILT_DEG, MAX_TILT_DEG);
        let grip_cmd = action
            .get(5)
            .copied()
            .filter(|v| v.is_finite())
            .unwrap_or(self.world.grip_cmd)
            .clamp(0.0, 1.0);
        let mut events = Vec::new();
        let before = self.world.ee;
        self.world.grip_cmd = grip_cmd;
        self.move_arm(d, dyaw, dtilt, &mut events);
        // Gripper: moves a third of its range per step; crossing 0.5 grasps or releases.
        let old = self.world.grip;
        let new = old + (grip_cmd - old).clamp(-0.34, 0.34);
        self.world.grip = new;
        if old >= 0.5 && new < 0.5 {
            self.try_grasp(&mut events);
        } else if old < 0.5 && new >= 0.5 {
            self.release(&mut events);
        }
        // World events: slips and drops grow with speed.
        let speed = crate::math::norm(sub(self.world.ee, before));
        if self.world.chip_held() && !self.world.seated {
            if chance(&mut self.rng, self.cfg.slip_rate * (speed - 10.0).max(0.0)) {
                if let ChipState::Held { off, tilt_off } = self.world.chip_state {
                    let off = [
                        off[0] + gauss(&mut self.rng) * 0.8,
                        off[1] + gauss(&mut self.rng) * 0.8,
                    ];
                    let tilt_off = tilt_off + gauss(&mut self.rng) * 1.5;
                    self.world.chip_state = ChipState::Held { off, tilt_off };
                    if self.world.error.is_none() {
                        self.open_error(ErrKind::Slip, &mut events);
                    }
                }
            } else if chance(&mut self.rng, self.cfg.drop_rate * (speed - 11.0).max(0.0)) {
                self.drop_chip(25.0);
                self.world.error = None;
                self.open_error(ErrKind::Drop, &mut events);
            }
        } else if self.world.pcb_held()
            && chance(&mut self.rng, self.cfg.drop_rate * (speed - 11.0).max(0.0))
        {
            self.drop_pcb(30.0);
            self.world.error = None;
            self.open_error(ErrKind::Drop, &mut events);
        }
        self.world.steps += 1;
        self.world.stage = if self.world.success {
            STAGES.len() - 1
        } else {
            self.compute_stage()
        };
        self.world.max_stage = self.world.max_stage.max(self.world.stage);
        if let Some((kind, s0)) = self.world.error {
            if self.error_resolved(kind, s0) {
                self.world.error = None;
            }
        }
        let terminated = self.world.success;
        if terminated {
            self.world.error = None;
        }
        let truncated = !terminated && self.world.steps >= self.cfg.max_steps;
        StepResult {
            obs: self.observe(),
            reward: if terminated { 1.0 } else { 0.0 },
            terminated,
            truncated,
            info: self.info(events),
        }
    }
}

/// Phase memory of the scripted chip operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Attempt {
    Fresh,
    Careless,
}

/// A scripted teleoperator for `chip-insertion` with a skill profile. It sees the privileged
/// world state through a drifting perception error and acts like a person with a
/// space-mouse: approach, align, descend, close; lift and retry after a jam.
#[derive(Debug, Clone)]
pub struct ChipOperator {
    params: ProfileParams,
    rng: ChaCha8Rng,
    noise: Noise,
    attempt: Attempt,
    reopening: bool,
    retreat: u32,
    last_error_seen: bool,
    /// Whether the last action was flawed (see [`Agent::suboptimal`]).
    flawed: bool,
    failures: u32,
}

impl ChipOperator {
    /// An operator with the built-in parameters of `profile`.
    pub fn new(profile: OperatorProfile) -> Self {
        Self::with_params(ProfileParams::of(profile))
    }

    /// An operator with explicit parameters.
    pub fn with_params(params: ProfileParams) -> Self {
        let mut rng = stream_rng(0);
        let noise = Noise::new(params, &mut rng);
        ChipOperator {
            params,
            rng,
            noise,
            attempt: Attempt::Fresh,
            reopening: false,
            retreat: 0,
            last_error_seen: false,
            flawed: false,
            failures: 0,
        }
    }

    fn new_attempt(&mut self, rate: f32) {
        self.attempt = if chance(&mut self.rng, rate) {
            Attempt::Careless
        } else {
            Attempt::Fresh
        };
    }

    /// Returns `false` when the operator gives up.
    fn failed(&mut self) -> bool {
        self.failures += 1;
        self.noise.resample(&mut self.rng);
        !chance(&mut self.rng, self.params.give_up_rate)
    }

    fn mv(
        &self,
        w: &ChipWorld,
        target: V3,
        speed: f32,
        yaw: f32,
        tilt: f32,
        grip: f32,
    ) -> Vec<f32> {
        let d = step_towards(w.ee, target, speed);
        let dyaw = wrap_deg(yaw - w.yaw).clamp(-MAX_YAW_DEG, MAX_YAW_DEG);
        let dtilt = (tilt - w.tilt).clamp(-MAX_TILT_DEG, MAX_TILT_DEG);
        vec![d[0], d[1], d[2], dyaw, dtilt, grip]
    }

    fn decide(&mut self, w: &ChipWorld) -> Option<Vec<f32>> {
        let speed = self.params.speed_mm;
        let dr = self.noise.drift;
        // A fresh error (missed grasp, jam, misplaced PCB) is a failed attempt.
        if w.in_error() && !self.last_error_seen {
            self.last_error_seen = true;
            if !self.failed() {
                return None;
            }
        }
        if !w.in_error() {
            self.last_error_seen = false;
        }
        if self.reopening {
            if w.grip > 0.95 {
                self.reopening = false;
                self.retreat = 6;
            }
            return Some(self.mv(w, w.ee, 0.0, w.yaw, w.tilt, 1.0));
        }
        if self.retreat > 0 {
            self.retreat -= 1;
            let up = [w.ee[0], w.ee[1], w.ee[2] + 10.0];
            return Some(self.mv(w, up, speed, w.yaw, w.tilt, 1.0));
        }
        let closed_empty = w.grip < 0.05 && !w.chip_held() && !w.pcb_held();
        if closed_empty && !w.chip_seated() {
            self.reopening = true;
            return Some(self.mv(w, w.ee, 0.0, w.yaw, w.tilt, 1.0));
        }
        if w.chip_seated() && w.chip_held() {
            return Some(self.mv(w, w.ee, 0.0, w.yaw, w.tilt, 1.0));
        }
        if !w.pcb_mounted() {
            if !w.pcb_held() {
                // Approach the PCB's centre, matching its yaw, then descend and close.
                let g = [w.pcb[0] + dr[0] * 4.0, w.pcb[1] + dr[1] * 4.0, w.pcb_top()];
                return Some(self.grasp_motion(w, g, w.pcb_yaw, 2.0, 3.0));
            }
            // Carry to the fixture, turning it to the fixture's yaw.
            let off = w.pcb_offset().unwrap_or([0.0; 3]);
            let mis = if self.attempt == Attempt::Careless {
                7.0
            } else {
                0.0
            };
            let goal_c = [FIXTURE[0] + dr[0] * 3.0, FIXTURE[1] + dr[1] * 3.0];
            let yaw_err = wrap_deg(w.pcb_yaw - mis);
            let target_yaw = w.yaw - yaw_err;
            let tgt_xy = [goal_c[0] - off[0], goal_c[1] - off[1]];
            let xy_err = dist_xy(w.pcb, [goal_c[0], goal_c[1], 0.0]);
            let aligned = xy_err < 1.0 && yaw_err.abs() < 1.0;
            let z_goal = if aligned {
                FIXTURE_TOP + PCB_HALF[2] + 1.0 - off[2]
            } else {
                70.0
            };
            let lifted = w.ee[2] > 60.0 || xy_err < 15.0;
            let target = if lifted {
                [tgt_xy[0], tgt_xy[1], z_goal]
            } else {
                [w.ee[0], w.ee[1], 70.0]
            };
            let sp = if xy_err < 15.0 { speed.min(4.0) } else { speed };
            let low = w.pcb[2] - PCB_HALF[2] - FIXTURE_TOP < 2.0;
            let grip = if aligned && low { 1.0 } else { 0.0 };
            return Some(self.mv(w, target, sp, target_yaw, 0.0, grip));
        }
        if !w.chip_held() {
            let g = [
                w.chip[0] + dr[0] * 2.0,
                w.chip[1] + dr[1] * 2.0,
                w.chip_top() - GRASP_BELOW_TOP_MM,
            ];
            return Some(self.grasp_motion(w, g, 0.0, 1.5, 2.0));
        }
        // Holding the chip over the mounted PCB.
        let s = w.slot();
        let goal = [s[0] + dr[0], s[1] + dr[1]];
        let err = [goal[0] - w.chip[0], goal[1] - w.chip[1]];
        let careless = self.attempt == Attempt::Careless;
        let tilt_goal = w.tilt
            - (w.chip_tilt
                - if careless {
                    self.noise.tilt * 2.0
                } else {
                    self.noise.tilt
                });
        if w.blocked().is_some() {
            // Jammed or wedged: lift and retry with a fresh look.
            self.retreat = 3;
            self.new_attempt(self.params.rush_rate);
            let up = [w.ee[0], w.ee[1], w.ee[2] + 6.0];
            return Some(self.mv(w, up, 6.0, 0.0, tilt_goal, 0.0));
        }
        let lat = (err[0] * err[0] + err[1] * err[1]).sqrt();
        let hover = RIM_Z + 12.0 + (CHIP_L_MM - GRASP_BELOW_TOP_MM);
        if lat > 4.0 {
            // Coarse alignment at hover height (lifting first when low).
            let z = if w.chip_bottom() < RIM_Z + 10.0 {
                w.ee[2] + 8.0
            } else {
                hover
            };
            let t = [w.ee[0] + err[0], w.ee[1] + err[1], z];
            return Some(self.mv(w, t, speed, 0.0, tilt_goal, 0.0));
        }
        let tol = if careless { 1.5 } else { 0.12 };
        let tilt_ok = careless || (w.chip_tilt - self.noise.tilt).abs() < 0.3;
        if w.chip_bottom() > RIM_Z + 3.0 && (lat > tol || !tilt_ok) {
            // Fine alignment: small, slow corrections above the rim.
            let t = [w.ee[0] + err[0], w.ee[1] + err[1], w.ee[2]];
            return Some(self.mv(w, t, (lat * 0.8).clamp(0.2, 3.0), 0.0, tilt_goal, 0.0));
        }
        // Descend, still correcting laterally (blocked by the guides once inside the slot).
        let dz = if w.chip_bottom() > RIM_Z + 3.0 {
            3.0
        } else {
            2.0
        };
        let down = [
            w.ee[0] + err[0].clamp(-0.3, 0.3),
            w.ee[1] + err[1].clamp(-0.3, 0.3),
            w.ee[2] - dz,
        ];
        Some(self.mv(w, down, dz + 0.5, 0.0, tilt_goal, 0.0))
    }

    /// Approach `g` from above at yaw `yaw`, descend when within `tol_mm` horizontally and
    /// `tol_deg` in yaw, close at the grasp height.
    fn grasp_motion(
        &mut self,
        w: &ChipWorld,
        g: V3,
        yaw: f32,
        tol_mm: f32,
        tol_deg: f32,
    ) -> Vec<f32> {
        let careless = self.attempt == Attempt::Careless;
        let tol = if careless { 12.0 } else { tol_mm };
        let lat = dist_xy(w.ee, g);
        let yaw_ok = wrap_deg(yaw - w.yaw).abs() < if careless { 15.0 } else { tol_deg };
        if w.grip < 0.5 {
            // Already closing: keep still.
            return self.mv(w, w.ee, 0.0, w.yaw, w.tilt, 0.0);
        }
        if lat > tol || !yaw_ok {
            let z = (g[2] + 30.0).max(if lat > 40.0 { 70.0 } else { 0.0 });
            let z = if w.ee[2] < g[2] + 20.0 && lat > tol {
                w.ee[2] + 10.0
            } else {
                z
            };
            let sp = if lat < 20.0 {
                self.params.speed_mm.min(4.0)
            } else {
                self.params.speed_mm
            };
            return self.mv(w, [g[0], g[1], z], sp, yaw, 0.0, 1.0);
        }
        if (w.ee[2] - g[2]).abs() > 1.0 {
            let sp = if careless { self.params.speed_mm } else { 6.0 };
            return self.mv(w, g, sp, yaw, 0.0, 1.0);
        }
        self.new_attempt(self.params.premature_grasp_rate);
        self.mv(w, g, 1.0, yaw, 0.0, 0.0)
    }
}

impl Agent<ChipEnv> for ChipOperator {
    fn reset(&mut self, seed: u64) {
        self.rng = stream_rng(seed);
        self.noise = Noise::new(self.params, &mut self.rng);
        self.attempt = Attempt::Fresh;
        self.reopening = false;
        self.retreat = 0;
        self.last_error_seen = false;
        self.failures = 0;
        self.flawed = false;
        self.new_attempt(self.params.premature_grasp_rate);
    }

    fn act(&mut self, env: &ChipEnv, _obs: &Observation, _info: &StepInfo) -> Option<ActionChunk> {
        let w = env.world();
        if self.noise.paused(&mut self.rng) {
            self.flawed = true;
            return Some(ActionChunk {
                actions: vec![vec![0.0, 0.0, 0.0, 0.0, 0.0, w.grip_cmd]],
            });
        }
        self.noise.advance(&mut self.rng);
        self.flawed = self.attempt == Attempt::Careless;
        let a = self.decide(w)?;
        if w.pcb_held()
            && self.attempt == Attempt::Fresh
            && w.ee[2] > 60.0
            && chance(&mut self.rng, self.params.misplace_rate / 20.0)
        {
            self.attempt = Attempt::Careless;
        }
        Some(ActionChunk { actions: vec![a] })
    }

    /// A hesitation pause, or an action of a careless attempt (premature grasp, rushed
    /// alignment, misplaced PCB).
    fn suboptimal(&self) -> bool {
        self.flawed
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truth_table_cells() {
        let c = 0.8;
        // Centred and upright: fits.
        assert_eq!(
            insertion_outcome(0.0, 0.0, 0.0, 0.0, c),
            InsertOutcome::Inserted
        );
        // 0.3 mm off with 0.4 mm half-gap: fits.
        assert_eq!(
            insertion_outcome(0.3, -0.3, 0.0, 0.0, c),
            InsertOutcome::Inserted
        );
        // 0.5 mm off: the edge lands on the rim.
        assert_eq!(
            insertion_outcome(0.5, 0.0, 0.0, 0.0, c),
            InsertOutcome::JamOnRim
        );
        assert_eq!(
            insertion_outcome(0.0, 0.45, 0.0, 0.0, c),
            InsertOutcome::JamOnRim
        );
        // 1.5 deg: 12 cos + 20 sin = 11.9959 + 0.5236 = 12.5195 <= 12.8: fits.
        assert_eq!(
            insertion_outcome(0.0, 0.0, 1.5, 0.0, c),
            InsertOutcome::Inserted
        );
        // 3 deg: 11.9836 + 1.0467 = 13.030 > 12.8: wedges.
        assert_eq!(
            insertion_outcome(0.0, 0.0, -3.0, 0.0, c),
            InsertOutcome::Wedged
        );
        // 1.5 deg with 0.2 mm offset: 12.5195 + 0.4 = 12.92 > 12.8: wedges.
        assert_eq!(
            insertion_outcome(0.2, 0.0, 1.5, 0.0, c),
            InsertOutcome::Wedged
        );
        // Yaw error beyond 2 deg jams.
        assert_eq!(
            insertion_outcome(0.0, 0.0, 0.0, 2.5, c),
            InsertOutcome::JamOnRim
        );
    }
}
