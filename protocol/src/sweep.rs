//! Wire types of parameter sweeps (`/v1/sweeps`): a base case, the parameters to vary (JSON
//! pointers into the case, with their values), and the sweep as the API shows it. Each member
//! of a sweep is an ordinary run; `docs/service.md` has the rules.

use std::fmt;

use serde::de::{MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use utoipa::ToSchema;
use utoipa::openapi::schema::{ArrayBuilder, ObjectBuilder, SchemaType};
use utoipa::openapi::{RefOr, Schema};

use crate::RunState;

/// Largest number of members one sweep may have.
pub const MAX_SWEEP_MEMBERS: u64 = 10_000;

/// The pointer `seeds` sets: the only seeded field of the case format.
pub const SEED_POINTER: &str = "/random_particles/seed";

/// Parameters of a sweep: JSON pointers into the case, each with its list of values, in the
/// order they were written (a JSON object, read and written in document order; a pointer
/// given twice is kept twice, and refused by the server).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Parameters(pub Vec<(String, Vec<serde_json::Value>)>);

impl Parameters {
    /// Whether there is no parameter.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

impl Serialize for Parameters {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for (pointer, values) in &self.0 {
            map.serialize_entry(pointer, values)?;
        }
        map.end()
    }
}

impl<'de> Deserialize<'de> for Parameters {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct Ordered;
        impl<'de> Visitor<'de> for Ordered {
            type Value = Parameters;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("an object of JSON pointers, each with a list of values")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Parameters, A::Error> {
                let mut out = Vec::new();
                while let Some((key, values)) =
                    map.next_entry::<String, Vec<serde_json::Value>>()?
                {
                    out.push((key, values));
                }
                Ok(Parameters(out))
            }
        }
        deserializer.deserialize_map(Ordered)
    }
}

impl utoipa::PartialSchema for Parameters {
    fn schema() -> RefOr<Schema> {
        ObjectBuilder::new()
            .description(Some(
                "JSON pointers into the case (`/fluid/de`), each with a non-empty list of values",
            ))
            .additional_properties(Some(
                ArrayBuilder::new()
                    .items(ObjectBuilder::new().schema_type(SchemaType::AnyValue))
                    .min_items(Some(1)),
            ))
            .into()
    }
}

impl ToSchema for Parameters {}

/// The window of the time averages of a sweep's summary: the samples at `t >= t_from`, or
/// those of the last `last_fraction` of each member's `t_end`. At most one of the two; neither:
/// the last half (`last_fraction = 0.5`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SweepWindow {
    /// Simulated time the window starts at (the same for every member; at most each
    /// member's `t_end`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub t_from: Option<f64>,
    /// The window is the last this fraction of each member's `t_end`, in (0, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub last_fraction: Option<f64>,
}

/// A sweep to submit (`POST /v1/sweeps`). The members are the product of the `grid` lists
/// (the first pointer varies slowest), times the `zip` lists taken in lockstep (all of one
/// length), times the `seeds`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct SweepRequest {
    /// The case every member starts from (docs/case-format.md); each member, the base with
    /// its values set, is validated as a case of its own.
    #[schema(value_type = shearflow_api::Case)]
    pub base: serde_json::Value,
    /// Pointers whose lists are combined as a product.
    #[serde(default, skip_serializing_if = "Parameters::is_empty")]
    pub grid: Parameters,
    /// Pointers whose lists go in lockstep: member k of the zip takes value k of each.
    #[serde(default, skip_serializing_if = "Parameters::is_empty")]
    pub zip: Parameters,
    /// Each seed multiplies the members and sets `/random_particles/seed` (the case format's
    /// one seeded field); refused for a base without `random_particles`.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub seeds: Vec<u64>,
    /// A name for the sweep (the members keep the base case's name).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// The window of the time averages in the summary.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub window: Option<SweepWindow>,
}

/// Members of a sweep by state.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
pub struct SweepCounts {
    /// Waiting for a worker.
    pub queued: u32,
    /// Held by a worker.
    pub running: u32,
    /// Reached `t_end`.
    pub succeeded: u32,
    /// Ended without reaching `t_end`.
    pub failed: u32,
    /// Cancelled.
    pub cancelled: u32,
}

impl SweepCounts {
    /// Counts one more member in `state`.
    pub fn add(&mut self, state: RunState) {
        match state {
            RunState::Queued => self.queued += 1,
            RunState::Running => self.running += 1,
            RunState::Succeeded => self.succeeded += 1,
            RunState::Failed => self.failed += 1,
            RunState::Cancelled => self.cancelled += 1,
        }
    }

    /// Members in a terminal state.
    pub fn terminal(&self) -> u32 {
        self.succeeded + self.failed + self.cancelled
    }

    /// Every member.
    pub fn total(&self) -> u32 {
        self.queued + self.running + self.terminal()
    }
}

/// One member of a sweep.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SweepMember {
    /// Its place in the sweep, from 0 (the order of the expansion).
    pub index: u32,
    /// Its run.
    pub run_id: i64,
    /// The run's state.
    pub state: RunState,
    /// The values it takes: pointer to value.
    #[schema(value_type = Object)]
    pub params: serde_json::Map<String, serde_json::Value>,
    /// The run.
    pub href: String,
}

/// Links from a sweep to its resources.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SweepLinks {
    /// This sweep.
    #[serde(rename = "self")]
    pub this: String,
    /// One CSV row per member: parameters, state, wall time, terminal metrics.
    pub summary: String,
    /// Where to POST to cancel every unfinished member.
    pub cancel: String,
    /// Where to POST to queue every cancelled member again.
    pub resume: String,
    /// Where to POST to queue every failed member again.
    pub retry_failed: String,
}

impl SweepLinks {
    /// The links of sweep `id`.
    pub fn of(id: i64) -> Self {
        let this = format!("/v1/sweeps/{id}");
        Self {
            summary: format!("{this}/summary.csv"),
            cancel: format!("{this}/cancel"),
            resume: format!("{this}/resume"),
            retry_failed: format!("{this}/retry-failed"),
            this,
        }
    }
}

/// A sweep as the API shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SweepView {
    /// The sweep's id.
    pub id: i64,
    /// Its name, if it has one.
    pub name: Option<String>,
    /// The user who submitted it.
    pub owner: String,
    /// When it was submitted.
    pub created_at: String,
    /// The pointers it varies, in the summary's column order.
    pub parameters: Vec<String>,
    /// The window of the summary's time averages.
    pub window: SweepWindow,
    /// How many members it has.
    pub member_count: u32,
    /// Members by state.
    pub counts: SweepCounts,
    /// Every member, by index (`GET /v1/sweeps/{id}`; absent in lists).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub members: Option<Vec<SweepMember>>,
    /// Related resources.
    pub links: SweepLinks,
}

/// One page of sweeps, newest first.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SweepList {
    /// The sweeps of this page (without their members).
    pub sweeps: Vec<SweepView>,
    /// Pass as `cursor` to get the next page; absent on the last page.
    pub next_cursor: Option<String>,
}

/// What a cancel, resume or retry-failed of a sweep did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct SweepAction {
    /// The members it changed (cancelled, flagged for cancel, or queued again).
    pub runs: Vec<i64>,
    /// The sweep after it.
    pub sweep: SweepView,
}

/// The sweep a run is a member of.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, ToSchema)]
pub struct RunSweep {
    /// The sweep's id.
    pub id: i64,
    /// The member's index in it.
    pub index: u32,
    /// The values the member takes: pointer to value.
    #[schema(value_type = Object)]
    pub params: serde_json::Map<String, serde_json::Value>,
}
