//! What a solve builds from the problem's structure alone, kept for the thread's next solve.
//!
//! Every transcription of one K has the same structure (sizes, Jacobian pattern, Hessian
//! layout), and building its Hessian pattern, stage layout and QP solvers anew was 5% of a
//! QOC solve and a tenth of a TOC one. A solve checks its part of the workspace out at its
//! start, keeps it only where the structure is its own, and checks it back in at its end; a
//! solve nested in another (the interior point's restoration) finds the part checked out and
//! builds its own.

use super::hessian::Hessian;
use super::interior_point::NewtonSystem;
use super::qp::Structured;
use super::qp::clarabel::ClarabelSolvers;
use super::{HessianLayout, Nlp};
use std::cell::RefCell;

/// What the structures of two problems must share for one's workspace to serve the other.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct StructureKey {
    pub n: usize,
    pub m: usize,
    pub layout: HessianLayout,
    pub jac_pattern: Vec<(usize, usize)>,
}

impl StructureKey {
    pub(super) fn of(nlp: &dyn Nlp) -> Self {
        Self {
            n: nlp.num_variables(),
            m: nlp.num_constraints(),
            layout: nlp.hessian_layout(),
            jac_pattern: nlp.jacobian_pattern(),
        }
    }
}

/// The SQP's structural part: the Hessian's pattern and the structured QP solvers of the
/// plain and penalty QPs.
pub(super) struct SqpStructure {
    pub hessian: Hessian,
    pub plain: Structured,
    pub penalty: Structured,
}

/// The SQP's share: its structure, kept for one problem structure, and clarabel's solvers,
/// kept for several.
#[derive(Default)]
pub(super) struct SqpWorkspace {
    structure: Option<(StructureKey, SqpStructure)>,
    pub clarabel: ClarabelSolvers,
}

impl SqpWorkspace {
    /// The structure kept for `key`, if that is the one kept.
    pub(super) fn structure_for(&mut self, key: &StructureKey) -> Option<SqpStructure> {
        self.structure
            .take()
            .filter(|(kept, _)| kept == key)
            .map(|(_, structure)| structure)
    }

    pub(super) fn keep_structure(&mut self, key: StructureKey, structure: SqpStructure) {
        self.structure = Some((key, structure));
    }
}

/// The thread's workspace: the SQP's share and the NLP interior point's Newton system.
#[derive(Default)]
struct Workspace {
    sqp: SqpWorkspace,
    newton: Option<(StructureKey, NewtonSystem)>,
}

thread_local! {
    static WORKSPACE: RefCell<Workspace> = RefCell::new(Workspace::default());
}

/// The SQP's share, checked out for one solve.
pub(super) fn check_out_sqp() -> SqpWorkspace {
    WORKSPACE.with(|w| std::mem::take(&mut w.borrow_mut().sqp))
}

pub(super) fn check_in_sqp(sqp: SqpWorkspace) {
    WORKSPACE.with(|w| w.borrow_mut().sqp = sqp);
}

/// The Newton system kept for `key`, if that is the one kept.
pub(super) fn check_out_newton(key: &StructureKey) -> Option<NewtonSystem> {
    let kept = WORKSPACE.with(|w| w.borrow_mut().newton.take());
    kept.filter(|(kept, _)| kept == key)
        .map(|(_, system)| system)
}

pub(super) fn check_in_newton(key: StructureKey, system: NewtonSystem) {
    WORKSPACE.with(|w| w.borrow_mut().newton = Some((key, system)));
}
