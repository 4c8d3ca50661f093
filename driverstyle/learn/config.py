"""Training configuration of Style BC and BC (:class:`TrainConfig`) and the names it chooses among."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from driverstyle.types import DriverstyleError

#: Algorithms that learn from the table alone, and those that learn in the simulator (GAIL, InfoGAIL).
TABLE_ALGOS: tuple[str, ...] = ("stylebc", "bc")
ADVERSARIAL_ALGOS: tuple[str, ...] = ("gail", "infogail")
ALGOS: tuple[str, ...] = TABLE_ALGOS + ADVERSARIAL_ALGOS
#: Algorithms whose policy takes a style vector (InfoGAIL's latent codes play the role of styles).
STYLED_ALGOS: tuple[str, ...] = ("stylebc", "infogail")
#: Policy priors: "none" (the paper's network) or "idm" (IDM plus a bounded learned residual).
PRIORS: tuple[str, ...] = ("none", "idm")
#: Initial IDM parameters of the "idm" prior, Treiber & Kesting's highway values (learned from
#: there): desired speed v0 33.3 m/s, time headway T 1.5 s, jam gap s0 2 m, maximum accel a
#: 1 m/s², comfortable decel b 1.5 m/s² (acceleration exponent δ = 4, fixed).
IDM_PRIOR_INIT: tuple[float, ...] = (33.3, 1.5, 2.0, 1.0, 1.5)
#: Entries of a physics-informed style vector after the IDM's log-ratios when the policy has the
#: lane-change head (``recipe.default_config``): read by that head alone, one per lane-change
#: parameter a MOBIL style sets (politeness, threshold, keep-right bias). The head reads the IDM
#: entries too but does not train them (they stay the car-following's). Without its own entries
#: the head reads a driver's style only through its IDM parameters, and drivers that follow
#: alike but change lanes differently (conservative and keep_speed) look alike to it. Checked on
#: validation rollouts (benchmarks/lane_changes.py --demos lc.parquet --rollout-seed 500 / 700
#: --rollouts 4 --simulate-vehicles 0, lane_changing seed 0), changes per km, aggressive /
#: conservative / keep_speed, against the experts' 1.17 / 0.46 / 0 and 1.06 / 0.62 / 0:
#:   with them   1.18 / 0.34 / 0 and 1.56 / 0.46 / 0, expected 1.42 / 0.14 / 0.02 and 1.42 / 0.30 / 0.02;
#:   5 entries   1.29 / 0.30 / 0 and 1.67 / 0.50 / 0, expected 1.53 / 0.13 / 0.08 and 1.58 / 0.30 / 0.07;
#: aggressive median lag gap 61 and 49 m with them, 77 and 49 m without (the experts' 35 and 27 m);
#: the car-following metrics as without (aggressive mean gap -3.1 / -7.1 % against -2.6 / -7.2 %).
#: With the head training the IDM entries as well the rates were alike (1.09 / 0.34 / 0, 1.60 /
#: 0.51 / 0) but the aggressive mean gap moved (-16.5 % at seed 500).
LANE_STYLE_DIM: int = 3
#: The lane-change head's priors: "none" (an MLP over its inputs) or "mobil" (MOBIL's incentive
#: criterion in a driver's own politeness, threshold and keep-right bias, plus a bounded learned
#: residual: ``networks.MobilPrior``).
LANE_PRIORS: tuple[str, ...] = ("none", "mobil")
#: Whose IDM weighs a driver's own gain in the "mobil" prior: "driver" (its own, the idm
#: prior's parameters of that driver: needs prior "idm" and lane_prior "mobil") or "reference"
#: (the rule's, :data:`driverstyle.lane_safety.REFERENCE_IDM`, as the incentive inputs).
LANE_OWN_GAINS: tuple[str, ...] = ("driver", "reference")


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Hyper-parameters of Style BC and BC. Defaults suit tables of a few to a few hundred drivers."""

    style_dim: int = 8  # d, length of a style vector c
    # Wide shared layers, a lighter policy head: θ is the state representation the paper has the
    # style policy borrow (it gets no backward pass there), so a Style BC step stays cheap next to
    # a BC step; a head narrower than 64 separates styles less reliably with n_styles.
    shared_sizes: tuple[int, ...] = (128, 128)  # widths of the shared layers θ (tanh), at least one
    policy_sizes: tuple[int, ...] = (64,)  # hidden widths of the policy layers ω, before the (mean, log_std) output
    k: float = 0.9  # Eq. 5: θ_style ← k·θ_style + (1−k)·θ_target each step; 0 copies, 1 freezes
    lr: float = 3e-3  # Adam learning rate of θ_target, ω_target and ω_style
    style_lr: float = 5e-2  # AdaGrad learning rate of the style vectors C (embeddings want a larger step)
    style_init_std: float = 0.1  # standard deviation of the random initial style vectors
    nll_beta: float = 1.0  # β of the β-NLL loss (0: plain Gaussian NLL); see beta_nll
    epochs: int = 40  # passes over the table
    warmup_epochs: int = 10  # n_styles only: first epochs with one vector per episode, before N are chosen among them
    # n_styles only: epochs between Eq. 6 re-selections. A net trained a while on one grouping
    # fits its majority before its exceptions, so Eq. 6 then moves the exceptions where they belong.
    reselect_epochs: int = 5
    restarts: int = 3  # n_styles only: independent runs (seeds seed, seed+1, …); the most likely grouping is kept
    batch_size: int = 256  # rows per minibatch
    history: int = 0  # previous rows of the episode in the observation
    # Safety by construction: every action is capped so that the follower's next speed is one it
    # could still stop from, after ``safe_reaction`` s, behind a leader braking at ``safe_decel``
    # (Krauss's safe speed). With safe_reaction ≥ dt a follower cannot close a gap faster than it
    # can stop, so leader replay never overlaps unless the leader brakes harder than that.
    safety: bool = True
    safe_decel: float = 4.0  # m/s², the leader's braking the follower must be able to match
    safe_reaction: float = 0.5  # s, the follower's reaction time in the safe speed (≥ dt)
    max_decel: float = 9.0  # m/s², the hardest a capped action brakes (SUMO's default emergencyDecel)
    # Shrinkage of a driver's action towards the population policy's, by the amount of data:
    # weight n / (n + shrink_rows) for a driver of n rows (see StyleBCModel.driver_weights); 0: none.
    shrink_rows: int = 0
    # Physics-informed policy (prior "idm"): the policy's mean acceleration is the IDM's (Treiber,
    # Hennecke & Helbing 2000) plus a learned residual of at most ``residual_bound``; the style
    # vector (style_dim 5) is the driver's log-ratios of the IDM parameters to the population's,
    # each within ±prior_bound, instead of an input of ω_style. "none": the paper's policy.
    prior: str = "none"
    residual_bound: float = 3.0  # m/s², the largest acceleration the network adds to the IDM's
    prior_bound: float = 1.0  # largest |log| ratio of a driver's IDM parameter to the population's
    # The lane-change head (keep / left / right beside the accel head): None turns it on exactly
    # when the table has lane changes (a non-trivial ``lane_change`` column); True forces it (the
    # table must carry the neighbour columns), False keeps the policy longitudinal.
    lane_changes: bool | None = None
    # Class weighting of the head's likelihood: class k's rows weigh f_k^−power (f_k its share of
    # rows), divided out again at inference so that the probabilities stay calibrated; 0: none,
    # 1: balanced. Chosen on validation (benchmarks/lane_head_validation.py): lane_changing, 4
    # drivers × 4 episodes × 60 s per style, seed 0, each driver's last episode validating, Style
    # BC with 40 epochs, open-loop expected lane changes per km (aggressive / conservative /
    # keep_speed; the experts' 1.21 / 0.33 / 0 on those episodes, 1.01 / 0.37 / 0 on all) and the
    # head's calibrated NLL (mnats per row):
    #   prior none: power 0   1.26 / 0.12 / 0.01, NLL  9.10; 0.5 1.47 / 0.10 / 0.01, 10.64;
    #               power 1   1.10 / 0.26 / 0.01, NLL 10.92;
    #   prior idm:  power 0   0.82 / 0.19 / 0.03, NLL  9.17; 0.5 0.92 / 0.21 / 0.01,  9.57;
    #               power 1   1.08 / 0.36 / 0.01, NLL 10.82.
    # Unweighted, the rare conservative changes are learned too rarely (−64 %, −42 %); balanced
    # weights reproduce both styles' rates best with either prior, at a slightly worse NLL
    # (which the few validation changes, ~10, make noisy). The rate is what a driver must keep.
    # With lane_safety (below) the same validation, as the rate left after the safety rule:
    # power 1 1.83 / 0.24 (seed 1: 1.60 / 0.20), 0.75 1.97 / 0.12, 0.5 2.21 / 0.08, 0 1.99 / 0.17.
    lane_class_power: float = 1.0
    # The head's left/right classes closed where MOBIL's safety criterion refuses the change (the
    # rule every adapter applies to a learned decision, lane_safety.safe_sides), in training and at
    # inference; a recorded change the rule refuses reads as keep. Without it the head spreads probability over
    # unsafe moments it cannot tell from safe ones, which the rule then drops in closed loop
    # (the validation above, after the rule: off 0.67 / 0.07 per km, on 1.83 / 0.24; closed loop on
    # rollout seeds 500+, experts there 1.16 / 0.50: off 0.62 / 0.33, on with lane_rest 1.21 / 0.30).
    lane_safety: bool = True
    # s: after a lane change a driver starts no other for this long (its left/right classes are
    # closed, in training and at inference; the controllers count the time per vehicle). None:
    # the shortest interval between two changes of one episode in the training table (MOBIL
    # experts: 2 s), or DEFAULT_LANE_REST (1 s) where none has two; train stores the value used.
    # Without it the head, which sees no lane-change history, turns straight back (measured:
    # a quarter of its changes within 0.2 s of the one before; the experts' shortest 2 s).
    lane_rest: float | None = None
    # s between two lane-change decisions of one driver at run time (None: one per step of the
    # table). The head learns per-step probabilities as without it; a controller then draws one
    # decision per vehicle every interval, at the vehicle's own phase (from its first controlled
    # step), with the per-step change probabilities × the steps per interval (interval / dt,
    # rounded up; observation.per_decision_probs). That is the per-step table of a driver who decides once
    # per interval at a phase the table does not show. A memoryless per-step draw waits at a
    # lasting opening as long as at a brief one: where a driver decides within a second of a
    # clear incentive, a per-step hazard of ~0.1 leaves a third of the openings still waiting
    # after 1 s, and takes the change later and at other gaps than the driver did. Chosen on
    # validation rollouts (benchmarks/lane_changes.py --demos lc.parquet --rollout-seed S
    # --rollouts 10 --simulate-vehicles 0 --train-set lane_decision_interval=X, lane_changing
    # seed 0, S 500 / 600 / 700 / 800), by the rule fixed before the runs: the lowest sum of the
    # 12 relative errors (rates, median lead and lag gaps; aggressive and conservative) over the
    # four seeds. Per step (None) 79 / 74 / 69 / 90 %, 312 % in all; 0.5 s 76 / 56 / 101 / 116,
    # 349 %; 1 s 74 / 53 / 79 / 103, 309 %. The totals differ by less than one seed's spread;
    # the aggressive median lag gap, too long per step (+32 / +39 / +11 / +47 %), is closer
    # with 1 s (+23 / +29 / +18 / +13 %). One second is also the decision interval of the
    # built-in experts' MOBIL and highway-env's (LANE_CHANGE_DELAY).
    lane_decision_interval: float | None = 1.0
    # The head's MOBIL inputs (observation.lane_incentive_features): per side the change's gain
    # in the driver's own and its new follower's acceleration, by the safety rule's IDM, beside
    # the raw gaps and speeds, so that a driver's politeness and threshold (how much of the new
    # follower's loss it weighs, how much gain it asks) are one weighting away for c to set.
    # The mobil lane prior (below, the default) reads them, and turns them on whatever this says.
    # As inputs of the MLP alone (lane_prior "none") they did no better on validation rollouts
    # (benchmarks/lane_changes.py --rollout-seed 500 / 700 --rollouts 4 --train-set
    # lane_incentive=true, lane_changing seed 0; changes per km and median lag gap,
    # aggressive / conservative): experts 1.17, 35 m /
    # 0.46, 138 m and 1.06, 27 m / 0.62, 93 m; off 1.29, 77 m / 0.30, 102 m and 1.67, 49 m /
    # 0.50, 86 m; on 1.08, 56 m / 0.30, 102 m and 1.89, 69 m / 0.55, 86 m (pooled aggressive
    # +33 % off, +34 % on). The clones' rate moves between the two traffic seeds by more than
    # the options differ.
    lane_incentive: bool = False
    # Decoupled weight decay (AdamW's) of the lane-change head ω_lane alone, per unit learning
    # rate and step; 0: none. Off by default. The head memorises its few weighted positives (in
    # its training table half its expected aggressive changes sit on 25 of 9,600 rows), and on
    # the experts' own rollouts in fresh traffic (benchmarks/lane_head_validation.py
    # lc.parquet --powers 1 --experts-seed 500 / 700 --seed 0 / 1 / 2 --train-set
    # lane_weight_decay=X, lane_changing seed 0) 0.3 gave a better NLL on both traffic seeds
    # (5.72 / 6.52 mnats per row against 6.61 / 7.69 without, mean of three training seeds) and
    # steadier rates (at seed 500, 0.1 gave 6.21 and 1 gave 5.78). In closed loop, what issue 20 checks
    # (benchmarks/lane_changes.py --rollout-seed 500 / 700 --rollouts 4), the rates hardly
    # moved: changes per km, aggressive / conservative, against the experts' 1.17 / 0.46 and
    # 1.06 / 0.62: 0.3 gave 1.09 / 0.30 and 1.85 / 0.43, none 1.29 / 0.30 and 1.67 / 0.50.
    lane_weight_decay: float = 0.0
    # The lane-change head's prior (LANE_PRIORS). "mobil" (networks.MobilPrior): each side's
    # logit is MOBIL's incentive criterion on the incentive inputs (lane_incentive's, which it
    # turns on), in the driver's politeness, threshold and keep-right bias read from c's lane
    # entries (the population's for the target policy and BC), plus the MLP's output within
    # ±lane_residual_bound logits. "none": the MLP alone. Why: the MLP alone fitted its training
    # table (weighted median lag gap of its expected aggressive changes 32.5 m, the experts'
    # 31.6) but not fresh traffic, where 43 % of its probability fell on moments MOBIL would not
    # change at, and every driver's accepted gaps regressed to about the same ~60 m.
    # Chosen on validation (benchmarks/lane_changes.py --demos lc.parquet --rollout-seed 500 /
    # 700 --rollouts 10 --simulate-vehicles 0 --train-set 'lane_prior="mobil"' --train-set
    # lane_residual_bound=B, lane_changing seed 0), Style BC against the experts on the same
    # episodes, changes per km / median lag gap, aggressive and conservative, seed 500 then 700:
    #   experts            1.05, 41.2 m / 0.47, 101.9 m;  1.14, 32.2 m / 0.53, 84.5 m
    #   none               1.31, 66.1 m / 0.37,  77.9 m;  1.32, 47.2 m / 0.42, 86.8 m
    #   mobil, bound 1     0.97, 54.5 m / 0.36, 108.3 m;  1.10, 35.6 m / 0.54, 115.1 m
    #   mobil, bound 0.5   0.92, 63.4 m / 0.44,  94.6 m;  1.07, 34.9 m / 0.56, 109.2 m
    # (sums of the 12 rate, lead- and lag-gap errors: none 234 %, bound 1 148 %, bound 0.5
    # 172 %); open loop on the experts' own rollouts (benchmarks/lane_head_validation.py's NLL,
    # mnats per row, seeds 500 / 700, training seeds 0 and 1): none 5.81-7.33 / 6.45-8.19,
    # bound 1 5.20-5.34 / 6.37-6.61, bound 0.5 4.97-5.05 / 6.18-6.27, bound 2 5.80-6.08 / 7.39-7.59.
    lane_prior: str = "mobil"
    lane_residual_bound: float = 1.0
    # Whose IDM weighs the mobil prior's own gain (LANE_OWN_GAINS). "driver" is MOBIL's own form
    # and fits the experts' decisions better open loop: on their fresh rollouts (seeds 500 / 700,
    # benchmarks/lane_head_validation.py --powers 1 --experts-seed S, training seeds 0 and 1) NLL
    # 4.88-4.93 / 5.99-6.19 mnats per row against 5.20-5.34 / 6.37-6.61, the weighted median lag
    # gap of its expected aggressive changes 41.2 / 28.4 m against 55.0 / 31.9 m (the experts'
    # 41.2 / 32.2), aggressive politeness 0.13-0.21 against 0.22-0.46 (true 0.1). Closed loop,
    # what issue 20 checks (benchmarks/lane_changes.py --demos lc.parquet --rollout-seed S
    # --rollouts 10 --simulate-vehicles 0 --train-set 'lane_own_gain="G"'), it did not do better:
    # the sum of the 12 relative errors (rates, median lead and lag gaps, aggressive and
    # conservative) at seeds 500 / 600 / 700 / 800 was 95 / 71 / 75 / 108 % for "driver"
    # against 79 / 74 / 69 / 90 % for "reference" (350 against 312 %), so "reference" stays.
    # With the 1-s decision interval (the same command): "driver" 72 / 85 / 86 / 59 %, 302 %,
    # against "reference" 74 / 53 / 79 / 103 %, 309 %; per seed −2 / +32 / +7 / −44 points, a
    # mean of −2 ± 16: no difference shown. Not switched: a default change needs the test,
    # simulate and highway-env runs redone, left for the next session. Seen on those runs so far
    # (test seeds, not a choice): every lane_changes.py check passes (error sum 35 against 36 %),
    # but simulate has 1 emergency braking (the default 0) and in the highway-env benchmark a
    # keep_speed driver changed lanes (2 in 48 SUMO episodes; the default's keep_speed none).
    lane_own_gain: str = "reference"
    log_std_min: float = -5.0  # clamp of the policy's log standard deviation, normalised accel units
    log_std_max: float = 2.0
    seed: int = 0  # seeds initialisation, shuffling and the warm-up's probes
    device: str = "cpu"

    def __post_init__(self) -> None:
        positive = ("style_dim", "epochs", "batch_size", "reselect_epochs", "restarts")
        bad = [f"{name}={getattr(self, name)!r}" for name in positive if not _is_int(getattr(self, name)) or getattr(self, name) < 1]
        bad += [f"{name}={getattr(self, name)!r}" for name in ("warmup_epochs", "history", "seed", "shrink_rows") if not _is_int(getattr(self, name)) or getattr(self, name) < 0]
        if not self.shared_sizes or not all(_is_int(s) and s > 0 for s in (*self.shared_sizes, *self.policy_sizes)):
            bad.append(f"shared_sizes={self.shared_sizes!r} policy_sizes={self.policy_sizes!r}")
        if not 0.0 <= self.k <= 1.0:
            bad.append(f"k={self.k!r} (must be in [0, 1])")
        if not (self.lr > 0 and self.style_lr > 0 and self.style_init_std >= 0):
            bad.append(f"lr={self.lr!r} style_lr={self.style_lr!r} style_init_std={self.style_init_std!r}")
        if not (self.safe_decel > 0 and self.safe_reaction > 0 and self.max_decel > 0):
            bad.append(f"safe_decel={self.safe_decel!r} safe_reaction={self.safe_reaction!r} max_decel={self.max_decel!r} (all must be positive)")
        if self.prior not in PRIORS:
            bad.append(f"prior={self.prior!r} (choose {' or '.join(PRIORS)})")
        elif self.prior == "idm" and _is_int(self.style_dim) and self.style_dim < len(IDM_PRIOR_INIT):
            bad.append(f"style_dim={self.style_dim!r} with prior 'idm' (its style vector begins with the {len(IDM_PRIOR_INIT)} IDM parameters' log-ratios: "
                       f"use style_dim={len(IDM_PRIOR_INIT)}, more for entries only the lane-change head reads, or prior 'none' for the paper's network)")
        if not (self.residual_bound > 0 and self.prior_bound > 0):
            bad.append(f"residual_bound={self.residual_bound!r} prior_bound={self.prior_bound!r} (both must be positive)")
        if self.lane_changes not in (None, True, False):
            bad.append(f"lane_changes={self.lane_changes!r} (choose None, True or False)")
        if isinstance(self.lane_class_power, bool) or not isinstance(self.lane_class_power, (int, float)) or not 0.0 <= self.lane_class_power <= 2.0:
            bad.append(f"lane_class_power={self.lane_class_power!r} (must be in [0, 2])")
        if self.lane_rest is not None and (isinstance(self.lane_rest, bool) or not isinstance(self.lane_rest, (int, float))
                                           or not 0.0 <= self.lane_rest <= 60.0):
            bad.append(f"lane_rest={self.lane_rest!r} (None, or seconds in [0, 60])")
        if self.lane_decision_interval is not None and (isinstance(self.lane_decision_interval, bool)
                                                        or not isinstance(self.lane_decision_interval, (int, float))
                                                        or not 0.0 <= self.lane_decision_interval <= 10.0):
            bad.append(f"lane_decision_interval={self.lane_decision_interval!r} (None, or seconds in [0, 10])")
        if not isinstance(self.lane_incentive, bool):
            bad.append(f"lane_incentive={self.lane_incentive!r} (choose True or False)")
        if isinstance(self.lane_weight_decay, bool) or not isinstance(self.lane_weight_decay, (int, float)) or not 0.0 <= self.lane_weight_decay <= 10.0:
            bad.append(f"lane_weight_decay={self.lane_weight_decay!r} (must be in [0, 10])")
        if self.lane_prior not in LANE_PRIORS:
            bad.append(f"lane_prior={self.lane_prior!r} (choose {' or '.join(LANE_PRIORS)})")
        if isinstance(self.lane_residual_bound, bool) or not isinstance(self.lane_residual_bound, (int, float)) or not self.lane_residual_bound > 0:
            bad.append(f"lane_residual_bound={self.lane_residual_bound!r} (logits, must be positive)")
        if self.lane_own_gain not in LANE_OWN_GAINS:
            bad.append(f"lane_own_gain={self.lane_own_gain!r} (choose {' or '.join(LANE_OWN_GAINS)})")
        elif self.lane_own_gain == "driver" and (self.prior != "idm" or self.lane_prior != "mobil"):
            bad.append(f"lane_own_gain='driver' with prior={self.prior!r} and lane_prior={self.lane_prior!r} (the driver's IDM is the idm "
                       "prior's and only the mobil lane prior weighs it: use prior 'idm' and lane_prior 'mobil', or lane_own_gain 'reference')")
        if not isinstance(self.lane_safety, bool):
            bad.append(f"lane_safety={self.lane_safety!r} (choose True or False)")
        if not self.log_std_min < self.log_std_max:
            bad.append(f"log_std range [{self.log_std_min}, {self.log_std_max}]")
        if bad:
            raise DriverstyleError(f"invalid training configuration: {'; '.join(bad)}")

    def to_dict(self) -> dict:
        """Plain str/int/float/list values, for the model file."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, values: dict) -> "TrainConfig":
        """Inverse of :meth:`to_dict`."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)
