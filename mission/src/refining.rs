//! What the sequencer makes of the fits of a stone's model near where the jaws left it (put
//! down, put back, flipped, or set on the wall), one map after another: which fit it takes,
//! when a look for another view is worth its swing, and when the stone is not where it was let
//! go and where it lies is unknown. The sequencer runs the fits and the looks; this decides.

use cairn_protocol::messages::{Pose, RefineMode};

use crate::wall_check::distance;

/// The limits of the judgement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// A fit farther than this from where the stone was let go, m, may have fitted something
    /// else and is taken only once a fit after a look agrees with it (`same_fit`).
    pub max_shift: f64,
    /// Two fits either side of a look agree within this, m.
    pub same_fit: f64,
    /// A fit within `max_shift` that explains less of the scene than this share gets a look,
    /// and the fit after it is taken instead.
    pub poor_fitness: f64,
    /// Fits either side of a look that both lie farther than this, m (or than `max_shift`,
    /// whichever is more), and apart, say the stone rolled off: where it lies is unknown.
    pub rolled_off: f64,
    /// Whether the cabin may turn for a look at all (`[mission.look] enabled`).
    pub looks: bool,
}

/// One fit of the model: its pose, its distance from where the stone was let go (m), the
/// share of the scene it explains, and how the journal describes it.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    pub pose: Pose,
    pub shift: f64,
    pub fitness: f64,
    pub detail: String,
}

/// What mapping answered to one refinement.
#[derive(Debug, Clone, PartialEq)]
pub enum Answer {
    Fit(Fit),
    /// Too few map points there (`too_few_points`): the stone is not in this map yet.
    NotInMap(String),
    /// Any other refusal, or no answer.
    Refused(String),
}

/// What to do next.
#[derive(Debug, Clone, PartialEq)]
pub enum Next {
    /// Turn the cabin for a look, then fit again in the map after it; why, for the log.
    Look(String),
    /// Fit again in the next map, without a look; why, for the log.
    NextMap(String),
    /// Decided.
    Done(Outcome),
}

/// What came of the refinement.
#[derive(Debug, Clone, PartialEq)]
pub struct Outcome {
    /// The fit taken; `None`: the pose stays where the stone was let go (or, `lost`, it is
    /// not there).
    pub pose: Option<Pose>,
    /// What came of it, for the journal.
    pub detail: String,
    /// Both fits lay farther than `rolled_off` and apart: the stone is not where it was let
    /// go, and where it lies is unknown.
    pub lost: bool,
    /// The report's counts this outcome adds to.
    pub counts: Vec<&'static str>,
}

/// The fits of one stone so far.
#[derive(Debug, Clone)]
pub struct Refining {
    limits: Limits,
    /// A far fit waiting for a second view.
    far: Option<Fit>,
    /// A poor fit within bounds waiting for a second view: taken if no second fit comes.
    poor: Option<Fit>,
    /// Looks taken: at most one to find the stone in the map and one to confirm a far fit.
    looks: usize,
}

const MAX_LOOKS: usize = 2;

impl Refining {
    pub fn new(limits: Limits) -> Refining {
        Refining {
            limits,
            far: None,
            poor: None,
            looks: 0,
        }
    }

    /// How the next fit is asked for: locally from where the stone was let go, until a fit
    /// has come out far or poor; then from every orientation there (`MultiStart`, the guess
    /// finished too): a stone let go may tip onto another face, which a local fit from the
    /// pose it had in the jaws only half explains (demos' put-downs fitted 34–42 cm off at
    /// 0.44–0.68 of the scene, twice alike, and the pick from there closed on nothing).
    pub fn mode(&self) -> RefineMode {
        if self.far.is_some() || self.poor.is_some() {
            RefineMode::MultiStart
        } else {
            RefineMode::Local
        }
    }

    /// Takes mapping's `answer` in one more map; `last_map`: no map will follow.
    pub fn answer(&mut self, answer: Answer, last_map: bool) -> Next {
        let may_look = self.limits.looks && self.looks < MAX_LOOKS && !last_map;
        match answer {
            Answer::Fit(fit) => {
                // A far fit is confirmed by one after a look that agrees with it, or replaced
                // by one that explains the scene well where the first did not.
                let poor_first = |first: &Fit| first.fitness < self.limits.poor_fitness;
                let confirmed = self.far.as_ref().is_some_and(|first| {
                    distance(&first.pose, &fit.pose) <= self.limits.same_fit
                        || (poor_first(first) && fit.fitness >= self.limits.poor_fitness)
                });
                let near = fit.shift <= self.limits.max_shift;
                if fit.fitness < self.limits.poor_fitness
                    && near
                    && self.poor.is_none()
                    && self.far.is_none()
                    && may_look
                {
                    let why = format!(
                        "the fit matches {:.0} % of the scene: a look for a second fit",
                        100.0 * fit.fitness
                    );
                    self.poor = Some(fit);
                    self.looks += 1;
                    return Next::Look(why);
                }
                if !near && !confirmed {
                    if let Some(poor) = self.poor.take() {
                        // The second fit lies far: the first, poor but near, stands.
                        return Next::Done(poor_taken(poor, format!("after a look the fit lay {}", fit.detail)));
                    }
                    if self.far.is_none() && may_look {
                        let why = format!("the fit lies {:.2} m off: a look to confirm it", fit.shift);
                        self.far = Some(fit);
                        self.looks += 1;
                        return Next::Look(why);
                    }
                    let rolled_off = self.limits.rolled_off.max(self.limits.max_shift);
                    let lost =
                        fit.shift > rolled_off && self.far.as_ref().is_some_and(|first| first.shift > rolled_off);
                    let first = self
                        .far
                        .take()
                        .map_or(String::new(), |first| format!("; before the look {}", first.detail));
                    return Next::Done(Outcome {
                        pose: None,
                        detail: format!("not refined: the fit lay {}{first}", fit.detail),
                        lost,
                        counts: vec!["refine_disagrees"],
                    });
                }
                let mut counts = vec!["refined"];
                if confirmed {
                    counts.push("refined_far");
                }
                let before = self
                    .poor
                    .take()
                    .map_or(String::new(), |first| format!("; before the look {}", first.detail));
                Next::Done(Outcome {
                    pose: Some(fit.pose),
                    detail: format!("refined {}{before}", fit.detail),
                    lost: false,
                    counts,
                })
            }
            // A stone just set down is not in the map until the LiDARs have swept it a few
            // times, and not at all where the arm's plane lies between their bands: the cabin
            // turns for a look (once), and a later map may hold it.
            Answer::NotInMap(why) if !last_map => {
                if self.looks == 0 && may_look {
                    self.looks += 1;
                    Next::Look(format!("not in the map yet: {why}"))
                } else {
                    Next::NextMap(format!("not in the map yet: {why}"))
                }
            }
            Answer::NotInMap(why) | Answer::Refused(why) => Next::Done(match self.poor.take() {
                Some(poor) => poor_taken(poor, format!("after a look: {why}")),
                None => Outcome {
                    pose: None,
                    detail: format!("not refined: {why}"),
                    lost: false,
                    counts: vec!["refine_refused"],
                },
            }),
        }
    }

    /// No map to fit in (mapping is silent): `why`.
    pub fn no_map(&self, why: &str) -> Outcome {
        Outcome {
            pose: None,
            detail: format!("not refined: no fresh map: {why}"),
            lost: false,
            counts: Vec::new(),
        }
    }

    /// The maps ran out before a decision (every one of them lacked the stone).
    pub fn maps_ran_out(&mut self) -> Outcome {
        match self.poor.take() {
            Some(poor) => poor_taken(poor, "no second fit".to_string()),
            None => Outcome {
                pose: None,
                detail: "not refined: never in the map".to_string(),
                lost: false,
                counts: Vec::new(),
            },
        }
    }
}

/// A poor fit taken when a look brought no better one; `after`, what the look brought.
fn poor_taken(poor: Fit, after: String) -> Outcome {
    Outcome {
        pose: Some(poor.pose),
        detail: format!("refined {}; {after}", poor.detail),
        lost: false,
        counts: vec!["refined_poor", "refined"],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ON_THE_WALL: Limits = Limits {
        max_shift: 0.06,
        same_fit: 0.05,
        poor_fitness: 0.8,
        rolled_off: 0.15,
        looks: true,
    };

    /// A fit `x` m along x from where the stone was let go (at the origin).
    fn fit(x: f64, fitness: f64) -> Answer {
        Answer::Fit(Fit {
            pose: at(x),
            shift: x.abs(),
            fitness,
            detail: format!("{:.1} cm", 100.0 * x),
        })
    }

    fn at(x: f64) -> Pose {
        Pose {
            translation: [x, 0.0, 0.0],
            ..Pose::IDENTITY
        }
    }

    /// The outcome of `answers` in successive maps (of 4), each look taken as asked.
    fn outcome(limits: Limits, answers: &[Answer]) -> (Outcome, usize) {
        let mut refining = Refining::new(limits);
        let mut looks = 0;
        for (i, answer) in answers.iter().enumerate() {
            match refining.answer(answer.clone(), i + 1 == 4) {
                Next::Done(outcome) => return (outcome, looks),
                Next::Look(_) => looks += 1,
                Next::NextMap(_) => {}
            }
        }
        (refining.maps_ran_out(), looks)
    }

    #[test]
    fn a_good_near_fit_is_taken_at_once() {
        let (out, looks) = outcome(ON_THE_WALL, &[fit(0.03, 0.9)]);
        assert_eq!((out.pose, out.lost, looks), (Some(at(0.03)), false, 0));
        assert_eq!(out.counts, vec!["refined"]);
    }

    #[test]
    fn a_far_fit_is_taken_only_when_the_fit_after_a_look_agrees() {
        let (out, looks) = outcome(ON_THE_WALL, &[fit(0.20, 0.9), fit(0.22, 0.9)]);
        assert_eq!((out.pose, looks), (Some(at(0.22)), 1));
        assert_eq!(out.counts, vec!["refined", "refined_far"]);
        // After the look it lies near: that fit is taken.
        let (out, _) = outcome(ON_THE_WALL, &[fit(0.20, 0.9), fit(0.02, 0.9)]);
        assert_eq!(out.pose, Some(at(0.02)));
    }

    #[test]
    fn a_poor_far_fit_is_replaced_by_a_good_one_after_the_look_and_asked_from_every_orientation() {
        let mut refining = Refining::new(ON_THE_WALL);
        assert_eq!(refining.mode(), RefineMode::Local);
        // A stone that tipped as it was let go: the local fit explains half the scene.
        assert!(matches!(refining.answer(fit(0.34, 0.45), false), Next::Look(_)));
        assert_eq!(refining.mode(), RefineMode::MultiStart);
        match refining.answer(fit(0.25, 0.92), false) {
            Next::Done(out) => {
                assert_eq!((out.pose, out.lost), (Some(at(0.25)), false));
                assert_eq!(out.counts, vec!["refined", "refined_far"]);
            }
            other => panic!("{other:?}"),
        }
        // A poor second fit neither confirms nor replaces a poor first one 9 cm from it.
        let (out, _) = outcome(ON_THE_WALL, &[fit(0.34, 0.45), fit(0.25, 0.6)]);
        assert_eq!((out.pose, out.lost), (None, true));
        // Nor does a good one replace a good first one it disagrees with.
        let (out, _) = outcome(ON_THE_WALL, &[fit(0.34, 0.9), fit(0.25, 0.95)]);
        assert_eq!(out.pose, None);
        // A poor near fit also gets its second fit from every orientation.
        let mut refining = Refining::new(ON_THE_WALL);
        assert!(matches!(refining.answer(fit(0.03, 0.6), false), Next::Look(_)));
        assert_eq!(refining.mode(), RefineMode::MultiStart);
    }

    #[test]
    fn a_stone_both_fits_find_far_off_and_apart_is_lost() {
        // A cold CI run's stone had rolled 0.8 m off as it was let go; its fits lay 64 and 58
        // cm from its plan and more than 5 cm apart.
        let (out, looks) = outcome(ON_THE_WALL, &[fit(0.64, 0.5), fit(-0.58, 0.5)]);
        assert_eq!((out.pose, out.lost, looks), (None, true, 1));
        assert!(out.detail.contains("before the look"), "{}", out.detail);
    }

    #[test]
    fn a_stone_whose_second_fit_lies_near_its_plan_is_kept_there_not_lost() {
        // A cold CI run: 50 cm off in 368 map points, then 6.1 cm off in 1163 after the look.
        let (out, _) = outcome(ON_THE_WALL, &[fit(0.50, 0.5), fit(0.061, 0.66)]);
        assert_eq!((out.pose, out.lost), (None, false));
        assert_eq!(out.counts, vec!["refine_disagrees"]);
        // Far first, then far the other way but within the roll-off bound: kept, not lost.
        let (out, _) = outcome(ON_THE_WALL, &[fit(0.40, 0.9), fit(-0.12, 0.9)]);
        assert_eq!((out.pose, out.lost), (None, false));
        // Near enough to refine but not to confirm, then far: kept at the plan.
        let (out, _) = outcome(ON_THE_WALL, &[fit(0.10, 0.9), fit(0.40, 0.9)]);
        assert_eq!((out.pose, out.lost), (None, false));
    }

    #[test]
    fn a_poor_near_fit_gets_a_look_and_stands_only_when_nothing_better_comes() {
        // The fit after the look is taken instead.
        let (out, looks) = outcome(ON_THE_WALL, &[fit(0.03, 0.6), fit(0.01, 0.95)]);
        assert_eq!((out.pose, looks), (Some(at(0.01)), 1));
        assert!(out.detail.contains("before the look"), "{}", out.detail);
        // The second lies far, or is refused, or the maps run out: the poor one stands.
        for then in [
            vec![fit(0.30, 0.9)],
            vec![Answer::Refused("timeout".into())],
            vec![Answer::NotInMap("0 points".into()), Answer::NotInMap("0 points".into())],
        ] {
            let answers: Vec<Answer> = std::iter::once(fit(0.03, 0.6)).chain(then).collect();
            let (out, _) = outcome(ON_THE_WALL, &answers);
            assert_eq!(out.pose, Some(at(0.03)), "{answers:?}: {}", out.detail);
            assert_eq!(out.counts, vec!["refined_poor", "refined"]);
        }
    }

    #[test]
    fn a_stone_not_in_the_map_gets_one_look_then_waits_for_later_maps() {
        let not_in_map = || Answer::NotInMap("0 points".into());
        let (out, looks) = outcome(ON_THE_WALL, &[not_in_map(), not_in_map(), fit(0.02, 0.9)]);
        assert_eq!((out.pose, looks), (Some(at(0.02)), 1));
        // In none of the four maps: kept, never fitted.
        let (out, looks) = outcome(ON_THE_WALL, &[not_in_map(), not_in_map(), not_in_map(), not_in_map()]);
        assert_eq!((out.pose, out.lost, looks), (None, false, 1));
        assert_eq!(out.counts, vec!["refine_refused"]);
    }

    #[test]
    fn without_looks_a_far_or_poor_fit_is_decided_at_once() {
        let no_looks = Limits {
            looks: false,
            ..ON_THE_WALL
        };
        let (out, looks) = outcome(no_looks, &[fit(0.03, 0.6)]);
        assert_eq!((out.pose, looks), (Some(at(0.03)), 0));
        let (out, looks) = outcome(no_looks, &[fit(0.50, 0.9)]);
        assert_eq!((out.pose, out.lost, looks), (None, false, 0));
    }

    #[test]
    fn a_stone_let_go_on_a_spot_takes_any_fit() {
        // Put down on a free spot it may roll: no bound on the shift.
        let spot = Limits {
            max_shift: f64::INFINITY,
            ..ON_THE_WALL
        };
        let (out, looks) = outcome(spot, &[fit(0.9, 0.9)]);
        assert_eq!((out.pose, looks), (Some(at(0.9)), 0));
    }
}
