//! The compute side of a worker: named OS threads, each owning one [`Compute`] (a `Pipeline`, or
//! a stand-in in tests) for its whole life, fed task inputs over a channel and answering over a
//! oneshot. Every task runs inside `catch_unwind`: a panic fails that task with its message, and
//! the thread rebuilds its compute (whose state the panic may have broken) and serves on.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::AtomicBool;
use std::sync::mpsc;
use std::sync::Arc;

use image::GrayImage;

use super::tasks::{self, FinalizeInput, StopFlags};
use super::TaskError;
use crate::blobs::Blobs;
use crate::domain::spec::PairBatch;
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

/// Builds one compute per thread, on that thread (ONNX sessions are created where they run).
pub type ComputeFactory = Arc<dyn Fn() -> Result<Box<dyn Compute>, PipelineError> + Send + Sync>;

/// The production factory: a `Pipeline` with `config`.
pub fn pipeline_factory(config: PipelineConfig) -> ComputeFactory {
    Arc::new(move || Pipeline::new(config.clone()).map(|p| Box::new(p) as Box<dyn Compute>))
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
        let build = || factory().map_err(|e| e.to_string());
        let mut compute = build();
        if let Err(why) = &compute {
            tracing::warn!(%why, "pipeline unavailable: prepare and pairs tasks will fail with this reason");
        }
        while let Ok(request) = rx.recv() {
            let stop = StopFlags { lease_lost: &request.lease_lost, shutdown: &request.shutdown };
            let outcome = catch_unwind(AssertUnwindSafe(|| match &request.input {
                TaskInput::Prepare { job, clip } => tasks::prepare(&mut compute, &blobs, *job, clip, &limits, &stop),
                TaskInput::Pairs { job, batch } => tasks::pairs(&mut compute, &blobs, *job, batch, &stop),
                TaskInput::Finalize(input) => tasks::finalize(&blobs, input),
            }));
            let result = outcome.unwrap_or_else(|panic| {
                let message = panic
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| panic.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                compute = build();
                Err(TaskError::Panic(message))
            });
            // The worker may have given up waiting (shutdown); then nobody needs the answer.
            let _ = request.reply.send(result);
        }
    })?;
    Ok(tx)
}
