//! An owned `rank` request, for Rust clients and the offline mode, and its encoding.

use crate::sections::SectionWriter;
use crate::view::Objective;
use crate::wire::{FieldId, RequestHeader, RequestKind, PROTOCOL_VERSION, REQUEST_MAGIC};

/// A row-major `rows × cols` f32 matrix.
#[derive(Debug, Clone, PartialEq)]
pub struct OwnedMatrix {
    pub data: Vec<f32>,
    pub rows: usize,
    pub cols: usize,
}

impl OwnedMatrix {
    pub fn new(data: Vec<f32>, rows: usize, cols: usize) -> Self {
        assert_eq!(
            data.len(),
            rows * cols,
            "matrix data length must be rows × cols"
        );
        Self { data, rows, cols }
    }
}

/// Scalar parameters as a client states them; `None` leaves the choice to the selector.
#[derive(Debug, Clone, PartialEq)]
pub struct RequestParams {
    pub objective: Objective,
    pub noise_var: Option<f64>,
    pub prior_var: Option<f64>,
    pub normalize: bool,
    pub batch_size: u32,
    pub seed: u64,
    /// `None`: one more than the largest task id in `block_task`/`target_tasks`, or the length
    /// of `task_counts`.
    pub n_tasks: Option<u32>,
}

impl Default for RequestParams {
    fn default() -> Self {
        Self {
            objective: Objective::Amf,
            noise_var: None,
            prior_var: None,
            normalize: true,
            batch_size: 1,
            seed: 0,
            n_tasks: None,
        }
    }
}

impl RequestParams {
    /// A request header with these parameters and `n_tasks`, without sections.
    pub fn header(&self, request_id: u64, n_tasks: u32) -> RequestHeader {
        let mut h: RequestHeader = bytemuck::Zeroable::zeroed();
        h.magic = REQUEST_MAGIC;
        h.protocol_version = PROTOCOL_VERSION;
        h.request_id = request_id;
        h.kind = RequestKind::Rank.code();
        h.objective = self.objective.code();
        h.noise_var = self.noise_var.unwrap_or(0.0);
        h.prior_var = self.prior_var.unwrap_or(0.0);
        h.seed = self.seed;
        h.batch_size = self.batch_size;
        h.n_tasks = n_tasks;
        h.normalize = u32::from(self.normalize);
        h
    }
}

/// The generic request of DESIGN.md §3 with owned arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct RankRequest {
    pub conditioning: Option<OwnedMatrix>,
    pub targets: OwnedMatrix,
    pub target_weights: Option<Vec<f32>>,
    pub target_tasks: Option<Vec<u32>>,
    pub candidates: OwnedMatrix,
    pub candidate_block: Vec<u32>,
    pub block_task: Vec<u32>,
    pub block_weight: Option<Vec<f32>>,
    pub task_counts: Option<Vec<u32>>,
    pub params: RequestParams,
}

impl RankRequest {
    /// The task count the request declares.
    pub fn n_tasks(&self) -> u32 {
        if let Some(n) = self.params.n_tasks {
            return n;
        }
        if let Some(c) = &self.task_counts {
            return c.len() as u32;
        }
        let max_id = self
            .block_task
            .iter()
            .chain(self.target_tasks.iter().flatten())
            .max();
        max_id.map_or(0, |&m| m + 1)
    }

    /// The header (without the section table) for request `request_id`.
    pub fn header(&self, request_id: u64) -> RequestHeader {
        self.params.header(request_id, self.n_tasks())
    }

    /// Header and payload words, sections in the canonical order.
    pub fn encode(&self, request_id: u64) -> (RequestHeader, Vec<u64>) {
        let mut w = SectionWriter::new();
        let matrix = |w: &mut SectionWriter, field, m: &OwnedMatrix| {
            w.push_f32(field, &[m.rows, m.cols], &m.data)
        };
        if let Some(c) = &self.conditioning {
            matrix(&mut w, FieldId::Conditioning, c);
        }
        matrix(&mut w, FieldId::Targets, &self.targets);
        if let Some(v) = &self.target_weights {
            w.push_f32(FieldId::TargetWeights, &[v.len()], v);
        }
        if let Some(v) = &self.target_tasks {
            w.push_u32(FieldId::TargetTasks, &[v.len()], v);
        }
        matrix(&mut w, FieldId::Candidates, &self.candidates);
        w.push_u32(
            FieldId::CandidateBlock,
            &[self.candidate_block.len()],
            &self.candidate_block,
        );
        w.push_u32(
            FieldId::BlockTask,
            &[self.block_task.len()],
            &self.block_task,
        );
        if let Some(v) = &self.block_weight {
            w.push_f32(FieldId::BlockWeight, &[v.len()], v);
        }
        if let Some(v) = &self.task_counts {
            w.push_u32(FieldId::TaskCounts, &[v.len()], v);
        }
        let mut header = self.header(request_id);
        header.payload_bytes = w.payload_bytes();
        let (payload, sections, n_sections) = w.finish();
        header.sections = sections;
        header.n_sections = n_sections;
        (header, payload)
    }
}
