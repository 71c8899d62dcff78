//! The compute side of a worker: named OS threads, each owning its [`Compute`]s (`Pipeline`s, or
//! stand-ins in tests) for its whole life, fed task inputs over a channel and answering over a
//! oneshot. A thread keeps one compute per distinct [`PipelineChoice`] its jobs asked for
//! ([`Computes`]), built on that thread the first time a job needs it and kept (ONNX sessions
//! are created where they run and never per pair); a choice whose models cannot load fails its
//! jobs with the reason, and the thread serves other choices on. Every task runs inside
//! `catch_unwind`: a panic fails that task with its message, and the thread drops its computes
//! (whose state the panic may have broken), to be rebuilt when next needed.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::AtomicBool;
use std::sync::mpsc;
use std::sync::Arc;

use image::GrayImage;

use super::tasks::{self, FinalizeInput, StopFlags};
use super::TaskError;
use crate::blobs::Blobs;
use crate::domain::spec::{PairBatch, PipelineChoice};
use crate::domain::{Clip, JobId};
use crate::geometry::{Intrinsics, RelativePose};
use crate::pipeline::decode::DecodeLimits;
use crate::pipeline::{
    Features, PairEstimate, Pipeline, PipelineConfig, PipelineError, StageTimings,
};
use crate::store::Completion;
use crate::telemetry::prior::{combine, PriorSource};

/// What a worker needs from the pipeline: the two calls the queue's tasks make. `Pipeline`
/// implements it; tests substitute their own to drive the service without a feature extractor.
pub trait Compute {
    fn extract(&mut self, image: &GrayImage) -> Result<(Features, StageTimings), PipelineError>;
    fn estimate_pair(
        &mut self,
        a: &Features,
        b: &Features,
        k_a: &Intrinsics,
        k_b: &Intrinsics,
    ) -> PairEstimate;

    /// [`Compute::estimate_pair`] with the camera's telemetry prior for the pair, when the clip
    /// has one; answers which prior the estimate used. The default ignores it (stand-ins).
    fn estimate_pair_with_telemetry(
        &mut self,
        a: &Features,
        b: &Features,
        k_a: &Intrinsics,
        k_b: &Intrinsics,
        _telemetry: Option<&RelativePose>,
    ) -> (PairEstimate, PriorSource) {
        let estimate = self.estimate_pair(a, b, k_a, k_b);
        let source = match estimate.prior {
            Some(_) => PriorSource::Regressor,
            None => PriorSource::None,
        };
        (estimate, source)
    }
}

impl Compute for Pipeline {
    fn extract(&mut self, image: &GrayImage) -> Result<(Features, StageTimings), PipelineError> {
        Pipeline::extract(self, image)
    }

    fn estimate_pair(
        &mut self,
        a: &Features,
        b: &Features,
        k_a: &Intrinsics,
        k_b: &Intrinsics,
    ) -> PairEstimate {
        Pipeline::estimate_pair(self, a, b, k_a, k_b)
    }

    fn estimate_pair_with_telemetry(
        &mut self,
        a: &Features,
        b: &Features,
        k_a: &Intrinsics,
        k_b: &Intrinsics,
        telemetry: Option<&RelativePose>,
    ) -> (PairEstimate, PriorSource) {
        let mut source = PriorSource::None;
        let estimate = Pipeline::estimate_pair_with(self, a, b, k_a, k_b, |regressed| {
            let (prior, used) = combine(telemetry, regressed.as_ref());
            source = used;
            prior
        });
        (estimate, source)
    }
}

/// Builds the compute for one pipeline choice, on the thread that calls it (ONNX sessions are
/// created where they run).
pub type ComputeFactory =
    Arc<dyn Fn(PipelineChoice) -> Result<Box<dyn Compute>, PipelineError> + Send + Sync>;

/// The production factory: each job's own pipeline, [`PipelineConfig::for_job`].
pub fn job_pipeline_factory() -> ComputeFactory {
    Arc::new(|choice| {
        Pipeline::new(PipelineConfig::for_job(choice)).map(|p| Box::new(p) as Box<dyn Compute>)
    })
}

/// A `Pipeline` with `config` whatever the job chose (tests and experiments that pin a config).
pub fn pipeline_factory(config: PipelineConfig) -> ComputeFactory {
    Arc::new(move |_| Pipeline::new(config.clone()).map(|p| Box::new(p) as Box<dyn Compute>))
}

/// One thread's computes, one per pipeline choice, each built on first use. A choice that could
/// not be built keeps its reason (loading is not retried per task; it fails the same way).
pub struct Computes {
    factory: ComputeFactory,
    built: HashMap<PipelineChoice, Result<Box<dyn Compute>, String>>,
}

impl Computes {
    pub fn new(factory: ComputeFactory) -> Self {
        Self {
            factory,
            built: HashMap::new(),
        }
    }

    /// The compute of `choice`, built now if this thread has not needed it yet.
    pub fn get(&mut self, choice: PipelineChoice) -> Result<&mut dyn Compute, TaskError> {
        let factory = &self.factory;
        let entry = self.built.entry(choice).or_insert_with(|| {
            factory(choice).map_err(|why| {
                tracing::warn!(%choice, %why, "pipeline unavailable: its jobs fail with this reason");
                why.to_string()
            })
        });
        match entry {
            Ok(compute) => Ok(compute.as_mut()),
            Err(why) => Err(TaskError::PipelineUnavailable(format!("{choice}: {why}"))),
        }
    }

    /// Drops every compute (after a panic); each is rebuilt when next needed.
    fn reset(&mut self) {
        self.built.clear();
    }
}

/// A task's input, gathered from the store by the async side.
pub enum TaskInput {
    Prepare { job: JobId, clip: Box<Clip> },
    Pairs { job: JobId, batch: PairBatch },
    Finalize(Box<FinalizeInput>),
}

/// One request to a compute thread.
pub struct ComputeRequest {
    pub input: TaskInput,
    pub lease_lost: Arc<AtomicBool>,
    pub shutdown: Arc<AtomicBool>,
    pub reply: tokio::sync::oneshot::Sender<Result<Completion, TaskError>>,
}

/// Starts a named compute thread; it ends when the sender is dropped.
pub fn spawn_compute_thread(
    name: String,
    factory: ComputeFactory,
    blobs: Blobs,
    limits: DecodeLimits,
) -> std::io::Result<mpsc::Sender<ComputeRequest>> {
    let (tx, rx) = mpsc::channel::<ComputeRequest>();
    std::thread::Builder::new().name(name).spawn(move || {
        let mut computes = Computes::new(factory);
        while let Ok(request) = rx.recv() {
            let stop = StopFlags {
                lease_lost: &request.lease_lost,
                shutdown: &request.shutdown,
            };
            let outcome = catch_unwind(AssertUnwindSafe(|| match &request.input {
                TaskInput::Prepare { job, clip } => {
                    tasks::prepare(&mut computes, &blobs, *job, clip, &limits, &stop)
                }
                TaskInput::Pairs { job, batch } => {
                    tasks::pairs(&mut computes, &blobs, *job, batch, &stop)
                }
                TaskInput::Finalize(input) => tasks::finalize(&blobs, input),
            }));
            let result = outcome.unwrap_or_else(|panic| {
                let message = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                computes.reset();
                Err(TaskError::Panic(message))
            });
            // The worker may have given up waiting (shutdown); then nobody needs the answer.
            let _ = request.reply.send(result);
        }
    })?;
    Ok(tx)
}
