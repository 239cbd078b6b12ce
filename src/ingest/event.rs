//! Ingestion events: what a MAVLink message means for the estimator, in SI units and the
//! vehicle's own time base, with no MAVLink types left in it.
//!
//! Times are microseconds since the vehicle booted, taken from the messages' own `time_usec` /
//! `time_boot_ms` fields, never from the wall clock.

/// Which message an IMU sample came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum ImuSource {
    /// HIGHRES_IMU (m/s²).
    HighresImu,
    /// RAW_IMU (milli-g on ArduPilot; raw counts elsewhere, which need a configured scale).
    RawImu,
    /// SCALED_IMU (milli-g).
    ScaledImu,
    /// SCALED_IMU2 (milli-g).
    ScaledImu2,
    /// SCALED_IMU3 (milli-g).
    ScaledImu3,
    /// DataFlash IMU instance 0 (record IMU, or IMU with `I` = 0), m/s².
    DataflashImu0,
    /// DataFlash IMU instance 1 (IMU2, or IMU with `I` = 1), m/s².
    DataflashImu1,
    /// DataFlash IMU instance 2 (IMU3, or IMU with `I` = 2), m/s².
    DataflashImu2,
    /// ULog `sensor_combined` accelerometer, m/s².
    UlogSensorCombined,
}

/// Which message a feedback sample came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum FeedbackSource {
    /// GPS_RAW_INT: the receiver's own solution.
    GpsRawInt,
    /// ODOMETRY.
    Odometry,
    /// ATT_POS_MOCAP.
    AttPosMocap,
    /// VISION_POSITION_ESTIMATE (position only).
    VisionPositionEstimate,
    /// LOCAL_POSITION_NED: the autopilot's own filter output, already fused with this IMU.
    LocalPositionNed,
    /// GLOBAL_POSITION_INT: the autopilot's own filter output, already fused with this IMU.
    GlobalPositionInt,
    /// DataFlash GPS instance 0 (GPS, or GPS with `I` = 0): the receiver's own solution.
    DataflashGps0,
    /// DataFlash GPS instance 1 (GPS2, or GPS with `I` = 1).
    DataflashGps1,
    /// ULog `vehicle_gps_position` and `sensor_gps` of one receiver, merged into one stream of
    /// its fixes (`crate::logs::px4_gps`): the receiver's own solution.
    UlogGps,
    /// Zero velocity and a held position: a vehicle known to be at rest ([`crate::at_rest`]).
    ZeroVelocity,
}

impl ImuSource {
    /// Every IMU source, best first: [`ImuSource::rank`] is the index here.
    pub const ALL: [ImuSource; 9] = [
        ImuSource::HighresImu,
        ImuSource::RawImu,
        ImuSource::ScaledImu,
        ImuSource::ScaledImu2,
        ImuSource::ScaledImu3,
        ImuSource::DataflashImu0,
        ImuSource::DataflashImu1,
        ImuSource::DataflashImu2,
        ImuSource::UlogSensorCombined,
    ];

    /// The MAVLink message name, as summaries and configuration files spell it.
    pub fn name(self) -> &'static str {
        match self {
            ImuSource::HighresImu => "HIGHRES_IMU",
            ImuSource::RawImu => "RAW_IMU",
            ImuSource::ScaledImu => "SCALED_IMU",
            ImuSource::ScaledImu2 => "SCALED_IMU2",
            ImuSource::ScaledImu3 => "SCALED_IMU3",
            ImuSource::DataflashImu0 => "DATAFLASH_IMU0",
            ImuSource::DataflashImu1 => "DATAFLASH_IMU1",
            ImuSource::DataflashImu2 => "DATAFLASH_IMU2",
            ImuSource::UlogSensorCombined => "ULOG_SENSOR_COMBINED",
        }
    }

    /// Preference rank (lower is better), the index in [`ImuSource::ALL`].
    pub fn rank(self) -> usize {
        match self {
            ImuSource::HighresImu => 0,
            ImuSource::RawImu => 1,
            ImuSource::ScaledImu => 2,
            ImuSource::ScaledImu2 => 3,
            ImuSource::ScaledImu3 => 4,
            ImuSource::DataflashImu0 => 5,
            ImuSource::DataflashImu1 => 6,
            ImuSource::DataflashImu2 => 7,
            ImuSource::UlogSensorCombined => 8,
        }
    }
}

impl FeedbackSource {
    /// Every feedback source, best first: raw sensors before the autopilot's filter output
    /// (ODOMETRY before VISION_POSITION_ESTIMATE because it carries velocity).
    /// [`FeedbackSource::rank`] is the index here.
    /// Onboard-log and at-rest sources come last: they never share a stream with MAVLink ones.
    pub const ALL: [FeedbackSource; 10] = [
        FeedbackSource::GpsRawInt,
        FeedbackSource::AttPosMocap,
        FeedbackSource::Odometry,
        FeedbackSource::VisionPositionEstimate,
        FeedbackSource::LocalPositionNed,
        FeedbackSource::GlobalPositionInt,
        FeedbackSource::DataflashGps0,
        FeedbackSource::DataflashGps1,
        FeedbackSource::UlogGps,
        FeedbackSource::ZeroVelocity,
    ];

    /// The MAVLink message name, as summaries and configuration files spell it.
    pub fn name(self) -> &'static str {
        match self {
            FeedbackSource::GpsRawInt => "GPS_RAW_INT",
            FeedbackSource::Odometry => "ODOMETRY",
            FeedbackSource::AttPosMocap => "ATT_POS_MOCAP",
            FeedbackSource::VisionPositionEstimate => "VISION_POSITION_ESTIMATE",
            FeedbackSource::LocalPositionNed => "LOCAL_POSITION_NED",
            FeedbackSource::GlobalPositionInt => "GLOBAL_POSITION_INT",
            FeedbackSource::DataflashGps0 => "DATAFLASH_GPS0",
            FeedbackSource::DataflashGps1 => "DATAFLASH_GPS1",
            FeedbackSource::UlogGps => "ULOG_GPS",
            FeedbackSource::ZeroVelocity => "ZERO_VELOCITY",
        }
    }

    /// Preference rank (lower is better), the index in [`FeedbackSource::ALL`].
    pub fn rank(self) -> usize {
        match self {
            FeedbackSource::GpsRawInt => 0,
            FeedbackSource::AttPosMocap => 1,
            FeedbackSource::Odometry => 2,
            FeedbackSource::VisionPositionEstimate => 3,
            FeedbackSource::LocalPositionNed => 4,
            FeedbackSource::GlobalPositionInt => 5,
            FeedbackSource::DataflashGps0 => 6,
            FeedbackSource::DataflashGps1 => 7,
            FeedbackSource::UlogGps => 8,
            FeedbackSource::ZeroVelocity => 9,
        }
    }

    /// True for the autopilot's own filter output, which is already fused with the IMU being
    /// calibrated (using it is allowed, but biases the estimate low).
    pub fn is_autopilot_filter_output(self) -> bool {
        matches!(
            self,
            FeedbackSource::LocalPositionNed | FeedbackSource::GlobalPositionInt
        )
    }

    /// True for external pose sources (motion capture, vision, odometry), which a ground station
    /// or companion computer sends under its own system id.
    pub fn is_external_pose(self) -> bool {
        matches!(
            self,
            FeedbackSource::AttPosMocap | FeedbackSource::VisionPositionEstimate | FeedbackSource::Odometry
        )
    }
}

/// One accelerometer sample, with the gyro's when the message carries it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuSample {
    /// Sample time (µs since boot).
    pub time_us: u64,
    /// Which message it came from.
    pub source: ImuSource,
    /// Specific force in the body frame (FRD), m/s².
    pub specific_force_body_mps2: [f64; 3],
    /// Angular rate in the body frame (FRD), rad/s; `None` when the message has none or its
    /// scale is unknown (PX4's RAW_IMU counts). Only the at-rest calibration reads it.
    pub angular_rate_body_radps: Option<[f64; 3]>,
}

/// One attitude sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttitudeSample {
    /// Sample time (µs since boot).
    pub time_us: u64,
    /// Unit quaternion (w, x, y, z) rotating body-frame (FRD) vectors into NED.
    pub q_body_to_ned: [f64; 4],
}

/// Where a feedback position is expressed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Position {
    /// Local north, east, down (m) in the source's own local frame.
    Ned([f64; 3]),
    /// WGS-84 latitude and longitude (degrees) and altitude above the ellipsoid or MSL (m);
    /// ingestion converts it to a local tangent plane around the first fix.
    Geodetic {
        /// Latitude (deg).
        lat_deg: f64,
        /// Longitude (deg).
        lon_deg: f64,
        /// Altitude (m, up).
        alt_m: f64,
    },
}

/// One feedback sample: position and/or velocity with the noise the source reports, if any.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FeedbackSample {
    /// Measurement time (µs since boot).
    pub time_us: u64,
    /// Which message it came from.
    pub source: FeedbackSource,
    /// The position, if the message has one.
    pub position: Option<Position>,
    /// Velocity north, east, down (m/s); `None` for a component the message does not carry.
    pub vel_ned_mps: [Option<f64>; 3],
    /// The source's own position standard deviation (north, east, down; m), if it reports one.
    pub pos_std_m: Option<[f64; 3]>,
    /// The source's own velocity standard deviation (m/s, same for every component), if any.
    pub vel_std_mps: Option<f64>,
}

/// MAVLink's MAV_LANDED_STATE, as far as ingestion cares.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LandedState {
    /// On the ground.
    OnGround,
    /// Taking off.
    Takeoff,
    /// Flying.
    InAir,
    /// Landing.
    Landing,
}

/// What the vehicle says about its flight: armed, and on the ground or in the air.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FlightState {
    /// Time (µs since boot); 0 when the message carries no time (HEARTBEAT).
    pub time_us: u64,
    /// Armed, when the message says.
    pub armed: Option<bool>,
    /// Landed state, when the message says.
    pub landed: Option<LandedState>,
}

/// Everything ingestion consumes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    /// An accelerometer sample.
    Imu(ImuSample),
    /// An attitude sample.
    Attitude(AttitudeSample),
    /// A position/velocity feedback sample.
    Feedback(FeedbackSample),
    /// Armed / landed state (the assembler ignores it; data selection uses it).
    Flight(FlightState),
}

impl Event {
    /// The event's time (µs since boot).
    pub fn time_us(&self) -> u64 {
        match self {
            Event::Imu(s) => s.time_us,
            Event::Attitude(s) => s.time_us,
            Event::Feedback(s) => s.time_us,
            Event::Flight(s) => s.time_us,
        }
    }
}
