//! Which vehicle a ground station talks to: the target found from its HEARTBEAT, and the
//! HEARTBEAT timing both sides keep.

use serde::Serialize;

use crate::params::Autopilot;

/// Own HEARTBEAT period (µs).
pub const HEARTBEAT_PERIOD_US: u64 = 1_000_000;
/// Parameter reads and stream commands count their timeouts only while the target's last
/// HEARTBEAT is younger than this (µs): a vehicle that went silent has not refused anything, and
/// the link timeout (seconds) would come too late to tell.
pub const FRESH_HEARTBEAT_US: u64 = 1_500_000;

/// The target vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct VehicleInfo {
    /// System id.
    pub system_id: u8,
    /// Component id.
    pub component_id: u8,
    /// Autopilot.
    pub autopilot: Autopilot,
}

impl VehicleInfo {
    /// The vehicle a HEARTBEAT from `header` announces, if a ground station looking for `target`
    /// should take it: its `autopilot` is one this tool knows, it is not another ground station,
    /// and it is the configured (system, component), where component 0 means any component of
    /// that system (`None`: the first autopilot heard). `run` and `revert` find their vehicle by
    /// this one rule, so a `revert` aimed where `run` was aimed finds the same vehicle.
    pub fn from_heartbeat(
        header: &mavlink::MavHeader,
        hb: &mavlink::dialects::ardupilotmega::HEARTBEAT_DATA,
        target: Option<(u8, u8)>,
    ) -> Option<Self> {
        let autopilot = Autopilot::from_mav(hb.autopilot)?;
        if hb.mavtype == mavlink::dialects::ardupilotmega::MavType::MAV_TYPE_GCS {
            return None;
        }
        let system_id = u8::try_from(header.system_id).ok()?;
        let component_id = header.component_id;
        if let Some((t_sys, t_comp)) = target
            && (t_sys != system_id || (t_comp != 0 && t_comp != component_id))
        {
            return None;
        }
        Some(Self {
            system_id,
            component_id,
            autopilot,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::MavHeader;
    use mavlink::dialects::ardupilotmega::{HEARTBEAT_DATA, MavAutopilot, MavType};

    fn hb(autopilot: MavAutopilot, mavtype: MavType) -> HEARTBEAT_DATA {
        HEARTBEAT_DATA {
            autopilot,
            mavtype,
            ..Default::default()
        }
    }

    fn from(sys: u32, comp: u8) -> MavHeader {
        MavHeader {
            system_id: sys,
            component_id: comp,
            sequence: 0,
        }
    }

    #[test]
    fn first_autopilot_heartbeat_is_the_vehicle_and_names_its_autopilot() {
        let quad = hb(MavAutopilot::MAV_AUTOPILOT_PX4, MavType::MAV_TYPE_QUADROTOR);
        let v = VehicleInfo::from_heartbeat(&from(3, 1), &quad, None).expect("a PX4 quad");
        assert_eq!((v.system_id, v.component_id, v.autopilot), (3, 1, Autopilot::Px4));
        let gcs = hb(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, MavType::MAV_TYPE_GCS);
        assert_eq!(VehicleInfo::from_heartbeat(&from(255, 190), &gcs, None), None);
        let other = hb(MavAutopilot::MAV_AUTOPILOT_GENERIC, MavType::MAV_TYPE_QUADROTOR);
        assert_eq!(VehicleInfo::from_heartbeat(&from(1, 1), &other, None), None);
    }

    #[test]
    fn component_zero_in_the_target_means_any_component_of_that_system() {
        let quad = hb(MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, MavType::MAV_TYPE_QUADROTOR);
        assert!(VehicleInfo::from_heartbeat(&from(7, 1), &quad, Some((7, 0))).is_some());
        assert!(VehicleInfo::from_heartbeat(&from(7, 1), &quad, Some((7, 1))).is_some());
        assert_eq!(VehicleInfo::from_heartbeat(&from(7, 2), &quad, Some((7, 1))), None);
        assert_eq!(VehicleInfo::from_heartbeat(&from(8, 1), &quad, Some((7, 0))), None);
    }
}
