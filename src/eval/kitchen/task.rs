//! The five FrankaKitchen tasks of R3M's evaluation and the full seed paper
//! (robohive v0.0.5's `kitchen_{task}-v3` registrations), named as robohive
//! names them without the `kitchen_` prefix and the version. This table is
//! the one place that knows which joint, site and fixture a task is about;
//! the environment, expert, controls, attention masks and reports read it.
//!
//! Each task sets one object joint's goal (robohive's `goal` dict); every
//! other object keeps its reset value as its goal; a step is solved when
//! every object joint is within 15% of its range of its goal (so opening the
//! hinge door or the microwave too far is not solved), and an episode
//! succeeds with more than 5 solved steps (`kitchen::Kitchen::solved`).
//!
//! robohive's scene names its joints and sites differently from the
//! gymnasium-robotics scene egossl loads; `robohive_names` maps them.

/// One of the five tasks.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Task {
    #[value(name = "sdoor_open")]
    SdoorOpen,
    #[value(name = "ldoor_open")]
    LdoorOpen,
    #[value(name = "light_on")]
    LightOn,
    #[value(name = "knob1_on")]
    Knob1On,
    #[value(name = "micro_open")]
    MicroOpen,
}

/// How the expert works a fixture (`expert::Expert`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Motion {
    /// Push the handle along world x (`sign` +1: +x) with closed fingers.
    Push { sign: i8 },
    /// Take the handle bar between the open fingers, close them and pull it along its arc.
    Pull,
    /// Push the end of a knob's bar round its axis with the closed fingertips, from `beside` (m, x) and `up` (m, z) of its centre.
    Lever { beside: f64, up: f64 },
}

impl Task {
    pub const ALL: [Task; 5] = [Task::SdoorOpen, Task::LdoorOpen, Task::LightOn, Task::Knob1On, Task::MicroOpen];

    pub fn name(self) -> &'static str {
        match self {
            Task::SdoorOpen => "sdoor_open",
            Task::LdoorOpen => "ldoor_open",
            Task::LightOn => "light_on",
            Task::Knob1On => "knob1_on",
            Task::MicroOpen => "micro_open",
        }
    }

    /// The task named `name`, or an error listing the valid names.
    pub fn by_name(name: &str) -> Result<Self, String> {
        Self::ALL.into_iter().find(|t| t.name() == name).ok_or_else(|| format!("unknown task `{name}` (tasks: {})", Self::names()))
    }

    pub fn names() -> String {
        Self::ALL.map(Task::name).join(", ")
    }

    /// The object joint the task moves (gymnasium-robotics scene).
    pub fn joint(self) -> &'static str {
        match self {
            Task::SdoorOpen => "slide_cabinet",
            Task::LdoorOpen => "left_hinge_cabinet",
            Task::LightOn => "light_switch",
            Task::Knob1On => "knob_Joint_1",
            Task::MicroOpen => "microwave",
        }
    }

    /// robohive's goal for that joint.
    pub const fn goal(self) -> f64 {
        match self {
            Task::SdoorOpen => 0.44,
            Task::LdoorOpen => -1.25,
            Task::LightOn => -0.7,
            Task::Knob1On => -1.57,
            Task::MicroOpen => -1.25,
        }
    }

    /// The handle the hand works on (robohive's `interact_site`, in the gymnasium scene's names).
    pub fn site(self) -> &'static str {
        match self {
            Task::SdoorOpen => "slide_site",
            Task::LdoorOpen => "hinge_site1",
            Task::LightOn => "light_site",
            Task::Knob1On => "knob1_site",
            Task::MicroOpen => "microhandle_site",
        }
    }

    /// The body whose geoms make up the fixture (attention masks, segmentation, the privileged labels' handle).
    pub fn fixture_body(self) -> &'static str {
        match self {
            Task::SdoorOpen => "slidelink",
            Task::LdoorOpen => "hingeleftdoor",
            Task::LightOn => "lightswitchroot",
            Task::Knob1On => "knob 1",
            Task::MicroOpen => "microdoorroot",
        }
    }

    /// robohive v0.0.5's (joint, interact site) for this task, as its registrations name them.
    pub fn robohive_names(self) -> (&'static str, &'static str) {
        match self {
            Task::SdoorOpen => ("slidedoor_joint", "slide_site"),
            Task::LdoorOpen => ("leftdoorhinge", "leftdoor_site"),
            Task::LightOn => ("lightswitch_joint", "light_site"),
            Task::Knob1On => ("knob1_joint", "knob1_site"),
            Task::MicroOpen => ("microjoint", "microhandle_site"),
        }
    }

    /// How the expert moves the fixture.
    pub fn motion(self) -> Motion {
        match self {
            Task::SdoorOpen => Motion::Push { sign: 1 },
            Task::LightOn => Motion::Push { sign: -1 },
            Task::LdoorOpen | Task::MicroOpen => Motion::Pull,
            Task::Knob1On => Motion::Lever { beside: -0.035, up: 0.035 },
        }
    }

    /// How far past the handle site (into the fixture) the open fingers go before closing on it (m).
    pub fn grasp_depth(self) -> f64 {
        match self {
            // The fingertips reach 5 cm past the hand site: at the middle of the knob bar's depth.
            Task::Knob1On => -0.045,
            _ => 0.0,
        }
    }

    /// How far above the handle site a grasping expert closes its fingers
    /// (m): the microwave's handle is a tall bar, and a grasp 8 cm up it
    /// keeps the arm inside its reach through the pull (docs/EVAL.md).
    pub fn grasp_height(self) -> f64 {
        match self {
            Task::MicroOpen => 0.08,
            _ => 0.0,
        }
    }

    /// The standard deviation of the noise on the executed arm commands while
    /// its demos are recorded (`expert::Perturbation`). The sliding door's
    /// 0.1 (`expert::DEMO_NOISE_SIGMA`) was chosen on its `state` control;
    /// the others' experts fail too often under it (light 38/50, knob 11/50,
    /// microwave 0/50 at commit `1331584`), so theirs are the largest of
    /// 0.1, 0.05, 0.03 that keeps most demos.
    pub const fn demo_noise(self) -> f64 {
        match self {
            Task::SdoorOpen => 0.1,
            Task::LightOn => 0.05,
            Task::Knob1On | Task::MicroOpen | Task::LdoorOpen => 0.03,
        }
    }

    /// The sign of the goal: progress is the joint value times this (the sliding door's opening in m, a hinge's angle in rad).
    pub fn direction(self) -> f64 {
        self.goal().signum()
    }
}

impl std::fmt::Display for Task {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// The default task list of a protocol: the sliding door, so studies written before tasks existed keep their meaning.
pub fn default_tasks() -> Vec<Task> {
    vec![sliding_door()]
}

/// The task of results and demos written before tasks existed.
pub fn sliding_door() -> Task {
    Task::SdoorOpen
}

#[cfg(test)]
mod tests {
    use super::Task;

    #[test]
    fn names_round_trip_and_bad_names_list_the_valid_ones() {
        for t in Task::ALL {
            assert_eq!(Task::by_name(t.name()), Ok(t));
            let json = serde_json::to_string(&t).unwrap();
            assert_eq!(json, format!("\"{}\"", t.name()));
        }
        let e = Task::by_name("sdoor").unwrap_err();
        assert!(e.contains("sdoor_open") && e.contains("micro_open"), "{e}");
    }
}
