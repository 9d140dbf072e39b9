//! The episode schema: one definition that the data generator (joyra-deploy) writes and the
//! dataset index (this crate) reads. The MCAP encoding of these types lives beside them.

use joyra_model::action_space::{Embodiment, ACTION_DIM};
use serde::{Deserialize, Serialize};

/// The four data sources of the paper.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Source {
    /// Rendered scene images with question/answer text.
    Web,
    /// Egocentric human-hand demonstrations, retargeted to the unified action space.
    Human,
    /// Scripted-expert demos in simulation, several embodiments.
    Sim,
    /// G1 demos with the noise of real hardware.
    Real,
}

impl Source {
    /// All sources in a stable order.
    pub const ALL: [Source; 4] = [Source::Web, Source::Human, Source::Sim, Source::Real];

    /// Stable lowercase name (`web`, `human`, `sim`, `real`).
    pub fn name(self) -> &'static str {
        match self {
            Source::Web => "web",
            Source::Human => "human",
            Source::Sim => "sim",
            Source::Real => "real",
        }
    }

    /// Parse a stable name.
    pub fn from_name(name: &str) -> Option<Source> {
        Source::ALL.into_iter().find(|s| s.name() == name)
    }
}

/// A pinhole camera: OpenCV convention (x right, y down, z forward).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraInfo {
    /// Stable name, e.g. `head`, `left_wrist`.
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// The camera's pose in the robot base frame: translation (m).
    pub base_from_camera_translation: [f64; 3],
    /// The camera's pose in the robot base frame: rotation as a unit quaternion (x, y, z, w).
    pub base_from_camera_rotation_xyzw: [f64; 4],
}

/// An RGB8 image from one camera.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Image {
    /// Name of the camera in [`EpisodeMeta::cameras`].
    pub camera: String,
    pub width: u32,
    pub height: u32,
    /// Row-major RGB, `width * height * 3` bytes.
    pub rgb: Vec<u8>,
}

/// One control tick of an episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Frame {
    /// Time since the episode start, nanoseconds.
    pub timestamp_ns: u64,
    /// One image per camera, in the order of [`EpisodeMeta::cameras`].
    pub images: Vec<Image>,
    /// State in the unified layout, [`ACTION_DIM`] values (unrealised dims are 0).
    pub state: Vec<f32>,
    /// Action commanded at this tick in the unified layout, [`ACTION_DIM`] values.
    pub action: Vec<f32>,
    /// The subtask being done at this tick ("pick up the cup").
    pub subtask: String,
}

/// A question/answer pair about an image (web source).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VqaPair {
    /// Index into [`Episode::frames`] of the frame the question is about.
    pub frame: usize,
    pub question: String,
    /// The answer; points and boxes are written with location tokens `<loc_XXX>`.
    pub answer: String,
}

/// What an episode is: its source, embodiment, task and cameras.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMeta {
    /// Unique within a data set, e.g. `sim-g1_gripper-cup-000042`.
    pub episode_id: String,
    pub source: Source,
    pub embodiment: Embodiment,
    /// Task name (`headphones`, `mouse`, `cup`, `croissant`, `food_scraps`, `remedy`).
    pub task: String,
    /// The seed that generated the scene.
    pub seed: u64,
    /// `easy` or `hard`.
    pub setting: String,
    /// The natural-language instruction.
    pub instruction: String,
    /// Control rate of the frames, Hz.
    pub control_hz: f64,
    /// The realised-dimension mask (`ACTION_DIM` entries).
    pub action_mask: Vec<bool>,
    pub cameras: Vec<CameraInfo>,
    /// For an embodiment declared in data ([`Embodiment::Declared`]): its own action and state
    /// vectors, value by value, and where each sits in the unified layout. Absent for the
    /// built-ins (whose layout the code knows), and then not written.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub embodiment_spec: Option<EmbodimentSpec>,
}

/// One value of a declared embodiment's own action or state vector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DimSpec {
    /// The robot's own name for it (`x`, `gripper`, `elbow`).
    pub name: String,
    /// Its index in the unified layout
    /// ([`joyra_model::action_space::slot_name`] names them: `right_arm_pose.x`).
    pub slot: usize,
    /// Its unit, for people (`m`, `rad`, `0..1`).
    #[serde(default)]
    pub unit: String,
}

/// How an embodiment declared in data lays out its own vectors: the robot's action and state
/// values in its own order, each mapped onto a unified dimension. Values are stored in the
/// robot's own units; the unified vector holds them unchanged at their slots.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EmbodimentSpec {
    /// The action vector, value by value.
    pub action: Vec<DimSpec>,
    /// The state vector, value by value.
    pub state: Vec<DimSpec>,
}

/// A whole episode in memory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    pub meta: EpisodeMeta,
    pub frames: Vec<Frame>,
    /// VQA pairs (web source; empty elsewhere).
    pub vqa: Vec<VqaPair>,
}

/// Length every state and action vector must have.
pub const VECTOR_LEN: usize = ACTION_DIM;
