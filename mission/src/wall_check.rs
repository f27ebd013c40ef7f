//! Whether a stone placed before still stands where the journal has it, once a new stone went
//! on beside it: judged from refinements of its model from its journalled pose, in the map
//! mapping publishes after the placement and, when that one is not plain, in one after a
//! look. A stone knocked off leaves the as-built (and the plans resting on it); one that moved
//! on the wall is journalled where it now lies.

use cairn_protocol::messages::Pose;

/// A placed stone is looked for when its bounding sphere comes this close to the new one's,
/// m: a stone set down may push those it touches, not those beyond.
pub const CHECK_REACH: f64 = 0.3;
/// At most this many stones are looked for after a placement, the nearest first.
pub const CHECKED_AT_MOST: usize = 6;
/// A confirmed fit this far from the journalled pose, m, is a stone off the wall (it fell or
/// rolled off its bed); nearer, it moved on the wall and is journalled where it lies.
pub const FELL_SHIFT: f64 = 0.15;

/// What one refinement from the journalled pose found.
#[derive(Debug, Clone, PartialEq)]
pub enum Seen {
    /// A fit: where, its distance from the journalled pose (m), and the share of the scene it
    /// explains.
    Fit { at: Pose, shift: f64, fitness: f64 },
    /// Next to nothing stands there in the map (`too_few_points`): the stone is gone from
    /// there (a stone on top would leave its own points).
    Empty,
    /// Any other refusal (a poor fit, a timeout): nothing to go on.
    Unsure,
}

/// What the wall check makes of a stone.
#[derive(Debug, Clone, PartialEq)]
pub enum Verdict {
    /// Where the journal has it.
    InPlace,
    /// Moved, still on the wall: journalled at this pose.
    Moved(Pose),
    /// Off the wall: where it now lies if both fits found it there, else unknown.
    Fell(Option<Pose>),
    /// The map does not say: left as it is.
    Unsure,
}

/// Limits of the judgement.
#[derive(Debug, Clone, Copy)]
pub struct Judge {
    /// A fit within this of the journalled pose, m, is the stone in place: from there a fit
    /// that barely moves found it (however little of it the map shows; a stone on the wall
    /// is half hidden by its neighbours).
    pub in_place_shift: f64,
    /// A fit that moves a stone must explain at least this share of the scene.
    pub good_fitness: f64,
    /// Two fits either side of a look agree within this, m.
    pub same_fit: f64,
}

impl Judge {
    /// Whether `seen` plainly finds the stone in place (else a look is worth taking).
    pub fn plain(&self, seen: &Seen) -> bool {
        matches!(seen, Seen::Fit { shift, .. } if *shift <= self.in_place_shift)
    }

    /// The verdict on `first` and, when it was not plain, on `second` (after a look; none when
    /// no look was possible). A move needs two good fits that agree (one may have snapped to
    /// a neighbour); a fall needs two such fits far off, or the place empty both times.
    pub fn verdict(&self, first: &Seen, second: Option<&Seen>) -> Verdict {
        if self.plain(first) {
            return Verdict::InPlace;
        }
        let Some(second) = second else {
            return Verdict::Unsure;
        };
        if self.plain(second) {
            return Verdict::InPlace;
        }
        match (first, second) {
            (
                Seen::Fit { at: a, fitness: fa, .. },
                Seen::Fit {
                    at: b,
                    shift,
                    fitness: fb,
                },
            ) if *fa >= self.good_fitness && *fb >= self.good_fitness && distance(a, b) <= self.same_fit => {
                if *shift > FELL_SHIFT {
                    Verdict::Fell(Some(*b))
                } else {
                    Verdict::Moved(*b)
                }
            }
            (Seen::Empty, Seen::Empty) => Verdict::Fell(None),
            _ => Verdict::Unsure,
        }
    }
}

/// How far apart two poses' origins lie, m.
pub(crate) fn distance(a: &Pose, b: &Pose) -> f64 {
    let d: f64 = (0..3).map(|k| (a.translation[k] - b.translation[k]).powi(2)).sum();
    d.sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    const JUDGE: Judge = Judge {
        in_place_shift: 0.06,
        good_fitness: 0.8,
        same_fit: 0.05,
    };

    fn at(x: f64) -> Pose {
        Pose {
            translation: [x, 0.0, 0.0],
            ..Pose::IDENTITY
        }
    }

    fn fit(x: f64, fitness: f64) -> Seen {
        Seen::Fit {
            at: at(x),
            shift: x.abs(),
            fitness,
        }
    }

    #[test]
    fn a_stone_is_in_place_moved_or_fallen_only_on_plain_or_agreeing_evidence() {
        // A fit near the journalled pose needs no look, however much of the stone is hidden.
        assert!(JUDGE.plain(&fit(0.03, 0.9)) && JUDGE.plain(&fit(0.05, 0.3)));
        assert!(!JUDGE.plain(&fit(0.08, 0.9)) && !JUDGE.plain(&Seen::Empty));
        assert_eq!(JUDGE.verdict(&fit(0.03, 0.4), None), Verdict::InPlace);
        // A far fit before the look, a plain one after it.
        assert_eq!(JUDGE.verdict(&fit(0.20, 0.5), Some(&fit(0.02, 0.9))), Verdict::InPlace);
        assert_eq!(JUDGE.verdict(&Seen::Empty, Some(&fit(0.01, 0.95))), Verdict::InPlace);
        // Two good fits that agree: moved on the wall, or off it.
        assert_eq!(
            JUDGE.verdict(&fit(0.10, 0.9), Some(&fit(0.11, 0.9))),
            Verdict::Moved(at(0.11))
        );
        assert_eq!(
            JUDGE.verdict(&fit(0.30, 0.9), Some(&fit(0.32, 0.85))),
            Verdict::Fell(Some(at(0.32)))
        );
        // The place empty both times: gone from there.
        assert_eq!(JUDGE.verdict(&Seen::Empty, Some(&Seen::Empty)), Verdict::Fell(None));
        // Fits that disagree, a poor one, a refusal, or no second look: nothing is changed.
        assert_eq!(JUDGE.verdict(&fit(0.10, 0.9), Some(&fit(0.30, 0.9))), Verdict::Unsure);
        assert_eq!(JUDGE.verdict(&fit(0.30, 0.5), Some(&fit(0.30, 0.9))), Verdict::Unsure);
        assert_eq!(JUDGE.verdict(&Seen::Unsure, Some(&Seen::Empty)), Verdict::Unsure);
        assert_eq!(JUDGE.verdict(&Seen::Empty, Some(&fit(0.3, 0.9))), Verdict::Unsure);
        assert_eq!(JUDGE.verdict(&Seen::Empty, None), Verdict::Unsure);
    }
}
