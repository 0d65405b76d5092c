//! The DTU robot's camera pose estimation (seed 000, chapters 2 and 5): so far the camera
//! alignment check of table 2.1 ([`alignment`]). The chessboard landmarks, EPnP and the
//! `vision_pose` recordings come next (issue 13).

pub mod alignment;
pub mod domain;

pub use domain::{VisionPoseDomain, KIND};
