//! Visual odometry sources (feature `vision`): ORB features + homography today; the Siamese
//! network and the hybrid come with issue 5.

#[cfg(feature = "vision")]
pub mod feature;
