//! tape (being written)
/// placeholder until the tape lands
#[derive(Debug)]
pub struct Tape;
/// placeholder until the tape lands
#[derive(Debug)]
pub struct Var;
