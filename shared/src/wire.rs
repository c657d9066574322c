//! The cell's wire concepts as enums: one `#[repr(u32)]` type each. Payload
//! fields carry the `u32` code (`code()`); a code read off the wire becomes
//! the enum with `TryFrom<u32>`, and an unknown code is an error there, never
//! a silent default.

/// Defines a `#[repr(u32)]` enum with its code, its name (also its config
/// and command-line spelling), `TryFrom<u32>`, `FromStr` and `Display`.
macro_rules! wire_enum {
    (
        $(#[$meta:meta])*
        $name:ident, $what:literal {
            $( $(#[$vmeta:meta])* $variant:ident = $code:literal => $text:literal, )*
        }
    ) => {
        $(#[$meta])*
        #[repr(u32)]
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
        pub enum $name {
            $( $(#[$vmeta])* #[serde(rename = $text)] $variant = $code, )*
        }

        impl $name {
            /// Every value, in code order.
            pub const ALL: &'static [$name] = &[$($name::$variant),*];

            /// The code carried in payloads.
            pub const fn code(self) -> u32 {
                self as u32
            }

            pub const fn name(self) -> &'static str {
                match self {
                    $($name::$variant => $text,)*
                }
            }

            /// Every code with its name, for clients of other languages.
            pub fn codes() -> Vec<(u32, &'static str)> {
                Self::ALL.iter().map(|v| (v.code(), v.name())).collect()
            }

            /// The valid names, for messages: "a, b".
            pub fn names() -> String {
                Self::ALL.iter().map(|v| v.name()).collect::<Vec<_>>().join(", ")
            }
        }

        impl TryFrom<u32> for $name {
            /// The unknown code.
            type Error = u32;
            fn try_from(code: u32) -> Result<Self, u32> {
                match code {
                    $($code => Ok($name::$variant),)*
                    other => Err(other),
                }
            }
        }

        impl std::str::FromStr for $name {
            type Err = String;
            fn from_str(s: &str) -> Result<Self, String> {
                Self::ALL
                    .iter()
                    .copied()
                    .find(|v| v.name() == s)
                    .ok_or_else(|| format!("unknown {} '{s}' (valid: {})", $what, Self::names()))
            }
        }

        impl std::fmt::Display for $name {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }
    };
}

wire_enum! {
    /// How the cell's clock runs.
    ClockMode, "clock" {
        /// Paced to the wall clock at the configured rate.
        Realtime = 0 => "realtime",
        /// Tick k + 1 only after the controller answered tick k: deterministic.
        Lockstep = 1 => "lockstep",
    }
}

wire_enum! {
    /// The control law.
    Law, "controller" {
        /// Independent joint control.
        Ijc = 0 => "ijc",
        /// IJC plus the Frenet-Serret sliding-mode contour correction.
        Cc = 1 => "cc",
    }
}

/// What the rest of the cell must know of each law. Each is an exhaustive
/// match, so a new law is named here by the compiler, not found later on a
/// slower path or as a false alarm.
impl Law {
    /// Whether the law commands the IJC current alone, known before the
    /// tick's kinematics: the loop then sends it first and leaves the
    /// contour work to the telemetry (`ControlLaw::command`).
    pub const fn commands_ijc_alone(self) -> bool {
        match self {
            Law::Ijc => true,
            Law::Cc => false,
        }
    }

    /// Whether the law's current beyond IJC's is the CC term, bounded by
    /// its switching gain: a switch between two such laws steps the current
    /// by at most that bound, which the job summary checks
    /// (`switch_bound_violations`).
    pub const fn beyond_ijc_is_the_cc_term(self) -> bool {
        match self {
            Law::Ijc | Law::Cc => true,
        }
    }
}

wire_enum! {
    /// A HAL fault, latched until the drives are enabled again (`HalStatus::fault`).
    Fault, "fault" {
        None = 0 => "none",
        /// No command for `command_timeout_ticks` (realtime) or `lockstep_timeout_ms` (lockstep).
        ControllerTimeout = 1 => "controller-timeout",
        /// A command carried a non-finite current.
        InvalidCommand = 2 => "invalid-command",
        /// The I^2 t integrator of a drive reached its limit.
        I2t = 3 => "i2t",
        /// Disabled on request.
        Operator = 4 => "operator",
        /// The joint left its configured range.
        JointLimit = 5 => "joint-limit",
        /// A command asked for more than the drives' peak current: limited to it.
        OverCurrent = 6 => "over-current",
    }
}

impl Fault {
    /// What the fault means, for the operator.
    pub const fn describe(self) -> &'static str {
        match self {
            Fault::None => "none",
            Fault::ControllerTimeout => "controller timeout: no current command in time",
            Fault::InvalidCommand => "invalid command: non-finite current rejected",
            Fault::I2t => "drive I2t limit reached",
            Fault::Operator => "disabled by operator",
            Fault::JointLimit => "joint left its range",
            Fault::OverCurrent => {
                "command over the peak current: limited and the drives switched off"
            }
        }
    }

    /// [`Fault::describe`] of a code read off the wire.
    pub fn describe_code(code: u32) -> &'static str {
        Fault::try_from(code).map_or("unknown fault", Fault::describe)
    }
}

wire_enum! {
    /// Why the controller refused a job's reference (`ControllerStatus::refusal`).
    Refusal, "refusal" {
        None = 0 => "none",
        /// A sample out of reach of where the robot is, or of the pose a lockstep
        /// reset puts it in (`controller.max_reference_step_rad`).
        TooFar = 1 => "too-far",
        /// A non-finite sample, or one outside the joint range or faster than
        /// the reference limits (`controller.max_reference_*`).
        Invalid = 2 => "invalid",
        /// A block that neither starts a new job nor continues the current one.
        OutOfSequence = 3 => "out-of-sequence",
        /// A block with no samples, or more than fit.
        BadCount = 4 => "bad-count",
    }
}

impl Refusal {
    /// What the refusal means, for the operator.
    pub const fn describe(self) -> &'static str {
        match self {
            Refusal::None => "none",
            Refusal::TooFar => "a reference sample is out of reach of where the robot is (controller.max_reference_step_rad)",
            Refusal::Invalid => "a reference sample is non-finite, outside the joint range, or faster than the reference limits (controller.max_reference_*)",
            Refusal::OutOfSequence => "a reference block neither starts a new job nor continues the current one",
            Refusal::BadCount => "a reference block has no samples or more than fit",
        }
    }

    /// [`Refusal::describe`] of a code read off the wire.
    pub fn describe_code(code: u32) -> &'static str {
        Refusal::try_from(code).map_or("unknown refusal", Refusal::describe)
    }
}

wire_enum! {
    /// The part of a job a reference sample belongs to (`ReferenceSample::segment`).
    Segment, "segment" {
        Hold = 0 => "hold",
        Approach = 1 => "approach",
        RampIn = 2 => "ramp-in",
        Feed = 3 => "feed",
        RampOut = 4 => "ramp-out",
    }
}

wire_enum! {
    /// The cell's state machine (`SupervisorState::state`, `cellctl status`).
    CellState, "cell state" {
        Idle = 0 => "idle",
        Approach = 1 => "approach",
        Run = 2 => "run",
        Done = 3 => "done",
        Fault = 4 => "fault",
    }
}

wire_enum! {
    /// The controller loop's state (`ControllerStatus::state`).
    LoopState, "controller state" {
        WaitingForHal = 0 => "waiting-for-hal",
        Running = 1 => "running",
        /// No sample for `controller.hal_timeout_ms`: the loop commands nothing.
        HalLost = 2 => "hal-lost",
    }
}

wire_enum! {
    /// What a `HalRequest` asks for.
    HalRequestKind, "HAL request" {
        Enable = 1 => "enable",
        Disable = 2 => "disable",
        /// Run the clock in mode `HalRequest::clock` from the next tick on.
        SetClock = 3 => "set-clock",
        /// Compute beside the live controller: the process `HalRequest::pid`
        /// becomes the shadow from the next sample on (0: no shadow).
        Shadow = 4 => "shadow",
        /// The shadow `HalRequest::pid` drives the robot from the next sample
        /// on, the live controller becomes the shadow (`HalRequest::reason`).
        Handover = 5 => "handover",
    }
}

wire_enum! {
    /// A controller process's part in the cell, as the HAL's samples name it
    /// (`ControllerStatus::role`).
    ControllerRole, "controller role" {
        /// Not named in the HAL's samples: before the HAL adopts it, or refused.
        Unowned = 0 => "unowned",
        /// Its commands drive the robot.
        Live = 1 => "live",
        /// Computes on the live samples; its commands are compared, never applied.
        Shadow = 2 => "shadow",
        /// Started to shadow, not yet registered or still taking the live state.
        Candidate = 3 => "candidate",
    }
}

wire_enum! {
    /// Why live and shadow swapped, or the shadow was dropped
    /// (`HalStatus::handover_reason`, `HalStatus::shadow_end`).
    HandoverReason, "hand-over reason" {
        None = 0 => "none",
        /// `cellctl handover`, or `cellctl shadow stop`.
        Operator = 1 => "operator",
        /// `cellctl handover --rollback`.
        Rollback = 2 => "rollback",
        /// Within the window, the new live controller missed
        /// `handover.max_missed_in_row` commands in a row.
        MissedCommands = 3 => "missed-commands",
        /// Within the window, the contour error passed `handover.contour_error_bound_m`.
        ContourError = 4 => "contour-error",
        /// The shadow sent nothing for `handover.shadow_timeout_ms`.
        Silent = 5 => "silent",
        /// The shadow sent a non-finite current.
        Garbage = 6 => "garbage",
        /// Within the window, a joint lagged its reference by more than
        /// `handover.tracking_error_bound_rad`.
        TrackingError = 7 => "tracking-error",
        /// The shadow's process is gone (exited, or killed) while a
        /// lockstep tick waited for its answer.
        Exited = 8 => "exited",
    }
}

impl HandoverReason {
    /// An automatic or operator's way back, counted as a rollback.
    pub const fn is_rollback(self) -> bool {
        matches!(
            self,
            HandoverReason::Rollback
                | HandoverReason::MissedCommands
                | HandoverReason::ContourError
                | HandoverReason::TrackingError
        )
    }
}

wire_enum! {
    /// What a `ControllerRequest` asks for.
    ControllerRequestKind, "controller request" {
        /// Switch the control law to `ControllerRequest::law` at the next cycle boundary.
        Switch = 1 => "switch",
        /// Drop the buffered reference and hold the current position.
        Abort = 2 => "abort",
        /// Re-synchronise the hold reference to the measured position.
        Resync = 3 => "resync",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_names_and_parsing_agree() {
        for c in ClockMode::ALL {
            assert_eq!(ClockMode::try_from(c.code()), Ok(*c));
            assert_eq!(c.name().parse::<ClockMode>(), Ok(*c));
        }
        assert_eq!(Law::try_from(7), Err(7));
        assert_eq!(Law::names(), "ijc, cc");
        assert_eq!(
            "pid".parse::<Law>(),
            Err("unknown controller 'pid' (valid: ijc, cc)".to_string())
        );
        assert_eq!(HalRequestKind::SetClock.code(), 3);
        assert_eq!(ControllerRequestKind::Resync.code(), 3);
        assert_eq!(LoopState::HalLost.code(), 2);
    }

    #[test]
    fn config_spellings_are_the_names() {
        #[derive(serde::Deserialize)]
        struct C {
            law: Law,
            clock: ClockMode,
        }
        let c: C = toml::from_str("law = \"cc\"\nclock = \"lockstep\"").unwrap();
        assert_eq!((c.law, c.clock), (Law::Cc, ClockMode::Lockstep));
    }
}
