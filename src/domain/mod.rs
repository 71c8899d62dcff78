//! Plain data types shared by the pipeline, the store and the API (ids, clips, jobs, tasks, pair
//! results). No IO here.

pub mod spec;
