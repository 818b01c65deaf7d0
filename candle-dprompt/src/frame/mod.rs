//! The pieces of an RGB-D frame that every layer shares: the dense depth map, the camera
//! intrinsics, and PIL's resampling of an image plane (what torchvision's PIL backend does
//! to the reference's inputs).

mod depth_map;
mod intrinsics;
pub mod resample;

pub use depth_map::DepthMap;
pub use intrinsics::Intrinsics;
pub use resample::Resample;
