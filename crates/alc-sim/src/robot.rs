//! The simulated robots and the real systems their constants come from.
//!
//! Every number that decides how the simulated world behaves — the sensor,
//! the odometry drift, when the SLAM accepts a loop closure and how precise
//! that closure is — is in this file, next to the system and file it comes
//! from. None of them was chosen by comparing the outcomes of runs; the
//! ones that have no outside source say so and say why they are what they
//! are. The planner's own model (`P_LC`, Sec. V-B) appears nowhere here:
//! the world does not know it, and the robot does not know the world.
//!
//! Two robots ([`RobotKind`]):
//!
//! * **`visual`** (the default; the paper's robot): a narrow-field-of-view
//!   depth camera, and loop closures by appearance as ORB-SLAM2 finds them,
//!   with no pose prior ([`VisualClosure`]).
//! * **`laser`**: a 360° scanner, and loop closures as slam_toolbox (Karto)
//!   finds them, by estimated position and a correlative scan match in a
//!   window around the estimate ([`LaserClosure`]).
//!
//! Three drift levels ([`Drift`]), reported side by side.

use crate::sensor::{DEFAULT_FOV, DepthSensor};

/// Which robot, sensor and SLAM the world copies.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum RobotKind {
    /// The paper's robot: a narrow depth camera, visual place recognition.
    Visual,
    /// A 360° laser scanner and slam_toolbox's loop-closure gating.
    Laser,
}

impl RobotKind {
    /// Both, the default first.
    pub const ALL: [RobotKind; 2] = [RobotKind::Visual, RobotKind::Laser];

    /// As the CLI and the CSV spell it.
    pub fn name(self) -> &'static str {
        match self {
            RobotKind::Visual => "visual",
            RobotKind::Laser => "laser",
        }
    }

    /// The kind named `name`.
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }

    /// The robot's sensor.
    ///
    /// * visual: the depth camera of an Intel RealSense D435 (datasheet:
    ///   depth field of view 87° × 58°), 4 m of usable range (the
    ///   datasheet's ideal range is 0.3–3 m; 4 m is where its depth error
    ///   is still about 2 %), 64 rays.
    /// * laser: the LDS-01 of the TurtleBot3 (ROBOTIS e-Manual, "LDS-01":
    ///   360°, 1° angular resolution, 0.12–3.5 m), so 360 rays of 3.5 m.
    pub fn sensor(self) -> DepthSensor {
        match self {
            RobotKind::Visual => DepthSensor { fov: DEFAULT_FOV, range: 4.0, rays: 64, ..DepthSensor::default() },
            RobotKind::Laser => DepthSensor { fov: std::f64::consts::TAU, range: 3.5, rays: 360, ..DepthSensor::default() },
        }
    }

    /// A keyframe after this much travel (m) or turning (rad).
    ///
    /// * laser: slam_toolbox's `minimum_travel_distance` 0.5 m and
    ///   `minimum_travel_heading` 0.5 rad
    ///   (`config/mapper_params_online_async.yaml`).
    /// * visual: 0.3 m or 0.5 rad. ORB-SLAM2 inserts keyframes by tracking
    ///   quality, not distance (`Tracking::NeedNewKeyFrame`), which a 2D
    ///   simulation does not have; 0.3 m keeps a 4 m camera's consecutive
    ///   views overlapping by far more than the 90 % ORB-SLAM2 asks before
    ///   it inserts a keyframe. Set before any run reported here.
    pub fn keyframe_spacing(self) -> (f64, f64) {
        match self {
            RobotKind::Visual => (0.3, 0.5),
            RobotKind::Laser => (0.5, 0.5),
        }
    }

    /// The loop-closure gating of the robot's SLAM.
    pub fn closure(self) -> ClosureModel {
        match self {
            RobotKind::Visual => ClosureModel::Visual(VisualClosure::ORB_SLAM2),
            RobotKind::Laser => ClosureModel::Laser(LaserClosure::SLAM_TOOLBOX),
        }
    }
}

/// When the SLAM accepts a loop closure: the world's law, from a real
/// system.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum ClosureModel {
    /// By appearance ([`VisualClosure`]).
    Visual(VisualClosure),
    /// By estimated position and scan matching ([`LaserClosure`]).
    Laser(LaserClosure),
}

impl ClosureModel {
    /// Standard deviation of an accepted loop closure's relative pose: x,
    /// y (m) and heading (rad).
    pub fn sigma(&self) -> [f64; 3] {
        match self {
            ClosureModel::Visual(v) => v.sigma,
            ClosureModel::Laser(l) => l.sigma,
        }
    }
}

/// Loop closure by appearance, as ORB-SLAM2 does it (`src/LoopClosing.cc`,
/// `src/KeyFrameDatabase.cc`), on the simulation's visual features (the
/// obstacle corners the sensor sees, [`crate::sensor::Features`]): no pose
/// prior, so where the robot *thinks* it is plays no part; it must actually
/// see again what an old keyframe saw.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct VisualClosure {
    /// A feature seen again after this many keyframes out of view is a
    /// re-observation, and the keyframes that saw it before are loop
    /// candidates. ORB-SLAM2 excludes the keyframes connected to the
    /// current one in its covisibility graph (`DetectLoopCandidates`'s
    /// `spConnectedKeyFrames`); the simulation has no covisibility graph,
    /// and a feature that has been out of view for 10 keyframes (3 m, or
    /// most of a turn) has left what tracking keeps. Ours; set before any
    /// run reported here.
    pub revisit_gap: usize,
    /// A candidate must share at least this many re-observed features with
    /// the current keyframe. A 2D rigid transform is fixed by two point
    /// matches; the third is the check that makes it a verified hypothesis
    /// (ORB-SLAM2's `ComputeSim3` asks 20 RANSAC inliers of the ~1,000 ORB
    /// features it extracts per frame, `ORBextractor.nFeatures`; the
    /// simulation's views hold a handful of corners).
    pub min_shared: usize,
    /// Consecutive keyframes that must each detect a consistent candidate:
    /// `mnCovisibilityConsistencyTh = 3` (`LoopClosing.cc`). Candidates of
    /// consecutive keyframes are consistent when they share a feature.
    pub consistency: usize,
    /// No loop closure within this many keyframes of the last one:
    /// `DetectLoop` returns early while `mpCurrentKF->mnId <
    /// mLastLoopKFid + 10`.
    pub min_keyframes_since_loop: usize,
    /// Standard deviation of the closure's relative pose (x, y in m,
    /// heading in rad): ORB-SLAM2's RGB-D trajectory error on TUM RGB-D
    /// (Mur-Artal & Tardós 2017, Table III: 0.4–3.6 cm), taken as 2 cm, and
    /// 0.01 rad.
    pub sigma: [f64; 3],
}

impl VisualClosure {
    /// ORB-SLAM2's constants, as above.
    pub const ORB_SLAM2: VisualClosure =
        VisualClosure { revisit_gap: 10, min_shared: 3, consistency: 3, min_keyframes_since_loop: 10, sigma: [0.02, 0.02, 0.01] };
}

/// Loop closure as slam_toolbox (Karto) does it:
/// `config/mapper_params_online_async.yaml` and
/// `lib/karto_sdk/src/Mapper.cpp` (`MapperGraph::TryCloseLoop`,
/// `FindPossibleLoopClosure`, `FindNearLinkedScans`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LaserClosure {
    /// Candidates are scans whose *estimated* position is within this of
    /// the current scan's: `loop_search_maximum_distance` 3.0 m. Scans
    /// linked to the current one through the graph within the same distance
    /// are not candidates (`FindPossibleLoopClosure` calls
    /// `FindNearLinkedScans` with it).
    pub search_distance: f64,
    /// Candidates come in chains of consecutive scans at least this long:
    /// `loop_match_minimum_chain_size` 10.
    pub min_chain: usize,
    /// The correlative search window around the estimate, half of
    /// `loop_search_space_dimension` 8.0 m: ±4 m in x and y.
    pub window_half: f64,
    /// ... and `coarse_search_angle_offset` ±0.349 rad.
    pub window_angle: f64,
    /// Resolution of the match's lookup grid: `loop_search_space_resolution`
    /// 0.05 m.
    pub resolution: f64,
    /// Its smear: `loop_search_space_smear_deviation` 0.03 m.
    pub smear: f64,
    /// Accepted when the fine response exceeds this:
    /// `loop_match_minimum_response_fine` 0.45 (the coarse one, 0.35, is
    /// implied).
    pub min_response: f64,
    /// Standard deviation of the closure's relative pose: the search
    /// resolution, 0.05 m, and `coarse_angle_resolution` 0.0349 rad.
    pub sigma: [f64; 3],
}

impl LaserClosure {
    /// slam_toolbox's defaults, as above.
    pub const SLAM_TOOLBOX: LaserClosure = LaserClosure {
        search_distance: 3.0,
        min_chain: 10,
        window_half: 4.0,
        window_angle: 0.349,
        resolution: 0.05,
        smear: 0.03,
        min_response: 0.45,
        sigma: [0.05, 0.05, 0.0349],
    };
}

/// Odometry drift: a random walk whose standard deviation grows with the
/// square root of the distance driven.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Drift {
    /// Heading, rad/√m.
    pub heading: f64,
    /// x and y, m/√m.
    pub translation: f64,
}

impl Drift {
    /// The Intel Research Lab's laser odometry (`data/graphs/intel.g2o`,
    /// its odometry edges composed over windows of 5–100 m against its own
    /// optimised poses; `scripts/drift-from-g2o.py`): heading 0.97° over
    /// 5 m, 2.0° over 50 m, 3.0° over 100 m, 0.005–0.0076 rad/√m, taken as
    /// 0.006; position 0.142 m over 5 m, which with that heading drift is
    /// 0.04 m/√m in x and y. The default.
    pub const INTEL_LAB: Drift = Drift { heading: 0.006, translation: 0.04 };

    /// About 1 % of the path: visual odometry as it is usually quoted
    /// (ORB-SLAM reports 0.2–1 % of trajectory size), heading 0.0025
    /// rad/√m, translation in the Intel lab's ratio (0.04 / 0.006).
    pub const ONE_PERCENT: Drift = Drift { heading: 0.0025, translation: 0.0025 * 0.04 / 0.006 };

    /// Twice the Intel lab's.
    pub const TWICE_INTEL: Drift = Drift { heading: 0.012, translation: 0.08 };

    /// The levels the experiment reports, low to high.
    pub const LEVELS: [Drift; 3] = [Drift::ONE_PERCENT, Drift::INTEL_LAB, Drift::TWICE_INTEL];

    /// The `odometry_sigma` of [`crate::explore::SimConfig`]: x, y, heading.
    pub fn sigma(self) -> [f64; 3] {
        [self.translation, self.translation, self.heading]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_the_constants_are_the_cited_ones() {
        for k in RobotKind::ALL {
            assert_eq!(RobotKind::from_name(k.name()), Some(k));
        }
        assert_eq!(RobotKind::from_name("sonar"), None);
        let laser = RobotKind::Laser.sensor();
        assert_eq!((laser.rays, laser.range), (360, 3.5));
        assert!((laser.fov - std::f64::consts::TAU).abs() < 1e-12);
        let visual = RobotKind::Visual.sensor();
        assert!((visual.fov.to_degrees() - 87.0).abs() < 1e-9);
        let ClosureModel::Laser(l) = RobotKind::Laser.closure() else { panic!("laser") };
        assert_eq!((l.search_distance, l.min_chain, l.window_half * 2.0, l.min_response), (3.0, 10, 8.0, 0.45));
        let ClosureModel::Visual(v) = RobotKind::Visual.closure() else { panic!("visual") };
        assert_eq!((v.consistency, v.min_keyframes_since_loop), (3, 10));
        // Translation in the Intel lab's ratio at every level.
        for d in Drift::LEVELS {
            assert!((d.translation / d.heading - 0.04 / 0.006).abs() < 1e-9);
        }
    }
}
