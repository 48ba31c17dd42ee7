"""Splitting a group into subgroups: Bertsekas' auction and the stochastic rule.

Paper: Michael & Kumar, RSS 2008, Sec. VI.  When a group must squeeze (V(s) > V_max,
docs/math.md section 9, eq. (17)) it splits into k subgroups that keep the current shape
(theta, s1, s2) with n_k robots each, sum n_k = N (docs/architecture.md, "Splits and
merges").  Who goes where is decided either by

* a market auction (Sec. VI-A, the paper's ref. [19], built on Bertsekas' forward
  auction): subgroup k is expanded into n_k identical *slots* (S = N slots in all),
  every unassigned robot bids for its best slot, raising that slot's price by
  (best net value - second best net value) + eps, the slot's previous holder becomes
  unassigned, and the auction stops when every robot holds a slot.  With the
  eps-complementary slackness this maintains, the final assignment is within N*eps
  of the optimal total benefit (Bertsekas, "The auction algorithm", 1988); or by
* the stochastic rule (Sec. VI-B, ref. [20]): each robot joins subgroup k with
  probability n_k / N, no communication, no capacity guarantee.

The auction is written as building blocks that a distributed supervisor can run as
rounds over the network (docs/architecture.md, "Splits and merges"): it owns an
:class:`AuctionState`, sends ``prices`` and ``slot_group`` to the robots, each robot answers with
:func:`bid` computed from its own row of benefits (:func:`slot_values`), and the
supervisor calls :meth:`AuctionState.resolve` on the bids of the round.  A robot that
does not answer is dropped with :meth:`AuctionState.remove_bidder`, which frees its
slot and shrinks the capacities (:func:`shrink_capacities`) so that slots and
robots stay equal in number.  :func:`auction` is the same loop run in one process
(Jacobi rounds: every unassigned robot bids against the same prices).

Shapes: N robots, K subgroups, S slots (S = number of robots still in the auction).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = [
    "AuctionRounds",
    "AuctionState",
    "auction",
    "bid",
    "half_capacities",
    "run_rounds",
    "shrink_capacities",
    "slot_groups",
    "slot_values",
    "split_benefit",
    "split_goals",
    "stochastic_split",
]


# --------------------------------------------------------------------------- validation


def _as_capacities(capacities: Sequence[int] | np.ndarray) -> np.ndarray:
    """Capacities as a (K,) int64 array; ValueError unless non-negative integers."""
    caps = np.asarray(capacities)
    if caps.ndim != 1:
        raise ValueError(f"capacities must be a 1-D sequence of ints, got shape {caps.shape}")
    if caps.size and caps.dtype.kind not in "iu":
        as_float = caps.astype(float)
        if not np.all(np.isfinite(as_float)) or not np.all(as_float == np.round(as_float)):
            raise ValueError(f"capacities must be integers, got {caps.tolist()}")
    caps = caps.astype(np.int64)
    if np.any(caps < 0):
        raise ValueError(f"capacities must be non-negative, got {caps.tolist()}")
    return caps


def _check_eps(eps: float) -> float:
    eps = float(eps)
    if not math.isfinite(eps) or eps <= 0.0:
        raise ValueError(f"eps must be a finite number > 0, got {eps}")
    return eps


def _check_benefit(benefit: np.ndarray, n_groups: int) -> np.ndarray:
    b = np.asarray(benefit, dtype=float)
    if b.ndim != 2:
        raise ValueError(f"benefit must have shape (N, K), got shape {b.shape}")
    if b.shape[1] != n_groups:
        raise ValueError(f"benefit has {b.shape[1]} columns but there are {n_groups} capacities")
    if not np.all(np.isfinite(b)):
        raise ValueError("benefit must be finite (no NaN or inf)")
    return b


# --------------------------------------------------------------------------- slots


def slot_groups(capacities: Sequence[int] | np.ndarray) -> np.ndarray:
    """Subgroup of every slot of the expanded problem (docs/architecture.md, "Splits and merges").

    Args:
        capacities: (K,) non-negative ints n_k.

    Returns:
        (S,) int array, S = sum n_k, slots grouped by subgroup in order:
        ``[0]*n_0 + [1]*n_1 + ...``.
    """
    caps = _as_capacities(capacities)
    return np.repeat(np.arange(caps.size, dtype=np.int64), caps)


def slot_values(benefit_row: np.ndarray, slot_group: np.ndarray) -> np.ndarray:
    """One robot's value of every slot: its benefit for the slot's subgroup.

    Args:
        benefit_row: (K,) benefit of this robot for each subgroup.
        slot_group: (S,) subgroup of each slot (:func:`slot_groups`).

    Returns:
        (S,) values, ``benefit_row[slot_group]``.
    """
    return np.asarray(benefit_row, dtype=float)[np.asarray(slot_group, dtype=np.int64)]


def bid(values_row: np.ndarray, prices: np.ndarray, eps: float) -> tuple[int, float]:
    """One robot's bid in a forward-auction round (Bertsekas; docs/architecture.md, "Splits
    and merges").

    The robot picks the slot j of largest net value w1 = values[j] - prices[j] and
    bids ``prices[j] + (w1 - w2) + eps``, where w2 is the best net value among the
    other slots (with a single slot the increment is eps).  Ties go to the lowest
    slot index, so the bid is deterministic.

    Args:
        values_row: (S,) the robot's value of each slot (:func:`slot_values`).
        prices: (S,) current slot prices.
        eps: bid increment, > 0.

    Returns:
        (slot index, bid price); the bid price is at least ``prices[slot] + eps``.
    """
    eps = _check_eps(eps)
    values = np.asarray(values_row, dtype=float)
    p = np.asarray(prices, dtype=float)
    if values.ndim != 1 or values.shape != p.shape or values.size == 0:
        raise ValueError(
            f"values_row and prices must be non-empty and of one shape (S,), "
            f"got {values.shape} and {p.shape}"
        )
    net = values - p
    j = int(np.argmax(net))
    w1 = float(net[j])
    if net.size == 1:
        increment = 0.0
    else:
        net[j] = -np.inf
        increment = w1 - float(np.max(net))
    return j, float(p[j]) + increment + eps


def shrink_capacities(capacities: Sequence[int] | np.ndarray, n_remaining: int) -> np.ndarray:
    """Reduce capacities so that they sum to the number of robots left.

    One unit at a time is taken from the largest capacity (the lowest index among
    equals), so the result is deterministic and the subgroups stay as even as they
    were.

    Args:
        capacities: (K,) non-negative ints.
        n_remaining: robots still in the auction, 0 <= n_remaining <= sum(capacities).

    Returns:
        (K,) int array summing to ``n_remaining``, elementwise <= ``capacities``.
    """
    caps = _as_capacities(capacities).copy()
    n_remaining = int(n_remaining)
    total = int(caps.sum())
    if n_remaining < 0 or n_remaining > total:
        raise ValueError(
            f"n_remaining must lie in [0, {total}] (the capacities' sum), got {n_remaining}"
        )
    for _ in range(total - n_remaining):
        caps[int(np.argmax(caps))] -= 1
    return caps


# --------------------------------------------------------------------------- state


@dataclass(eq=False)
class AuctionState:
    """State of a forward auction over slots, held by whoever runs the rounds.

    Attributes:
        slot_group: (S,) subgroup of each slot, grouped by subgroup in order.
        prices: (S,) current price of each slot.
        owner: (S,) robot holding each slot, or -1.
        assignment: (N,) slot held by each robot, or -1.
        active: (N,) False for robots removed from the auction.
        n_groups: K, the number of subgroups (some may have no slot).
        rounds: rounds resolved so far.

    Invariant: the number of slots equals the number of active robots, so the
    auction ends with every active robot holding a slot and every slot held.
    """

    slot_group: np.ndarray
    prices: np.ndarray
    owner: np.ndarray
    assignment: np.ndarray
    active: np.ndarray
    n_groups: int
    rounds: int = 0

    @classmethod
    def initial(cls, capacities: Sequence[int] | np.ndarray, n: int) -> AuctionState:
        """Fresh auction: every price 0, nobody assigned.

        Args:
            capacities: (K,) non-negative ints summing to ``n``.
            n: number of robots N.
        """
        caps = _as_capacities(capacities)
        n = int(n)
        if int(caps.sum()) != n:
            raise ValueError(f"capacities sum to {int(caps.sum())}, but there are {n} robots")
        s = slot_groups(caps)
        return cls(
            slot_group=s,
            prices=np.zeros(s.size),
            owner=np.full(s.size, -1, dtype=np.int64),
            assignment=np.full(n, -1, dtype=np.int64),
            active=np.ones(n, dtype=bool),
            n_groups=int(caps.size),
        )

    @property
    def capacities(self) -> np.ndarray:
        """(K,) current number of slots of each subgroup."""
        return np.bincount(self.slot_group, minlength=self.n_groups).astype(np.int64)

    def restart(self) -> None:
        """A new epsilon-scaling phase: every robot unassigned, the prices kept."""
        self.owner[:] = -1
        self.assignment[:] = -1

    def unassigned(self) -> np.ndarray:
        """Active robots without a slot, ascending ids, shape (U,)."""
        return np.flatnonzero(self.active & (self.assignment < 0))

    def done(self) -> bool:
        """True when every active robot holds a slot."""
        return self.unassigned().size == 0

    def groups(self) -> np.ndarray:
        """(N,) subgroup of each robot, -1 for robots without a slot or removed."""
        out = np.full(self.assignment.shape, -1, dtype=np.int64)
        held = self.assignment >= 0
        out[held] = self.slot_group[self.assignment[held]]
        return out

    def resolve(self, bids: Mapping[int, tuple[int, float]]) -> dict[int, int]:
        """Resolve one round of bids (Jacobi round of the forward auction).

        Every slot that received bids goes to its highest bidder (ties: the lowest
        robot id), its price rises to that bid, and its previous holder becomes
        unassigned.  Bids that cannot be current are ignored, as a supervisor must
        do with late network replies: from a removed robot, from a robot that holds a
        slot, or not above the slot's current price.

        Args:
            bids: {robot id: (slot index, bid price)}.

        Returns:
            {slot: winning robot} for the slots that changed hands.

        Raises:
            ValueError: a robot id or slot out of range, or a non-finite price.
        """
        n, s = self.assignment.size, self.slot_group.size
        best: dict[int, tuple[float, int]] = {}
        for robot, (slot, price) in sorted(bids.items()):
            robot, slot, price = int(robot), int(slot), float(price)
            if not 0 <= robot < n:
                raise ValueError(f"bid from unknown robot {robot} (there are {n})")
            if not 0 <= slot < s:
                raise ValueError(f"robot {robot} bid for slot {slot}, but there are {s} slots")
            if not math.isfinite(price):
                raise ValueError(f"robot {robot} bid a non-finite price {price}")
            if not self.active[robot] or self.assignment[robot] >= 0:
                continue
            if price <= self.prices[slot]:
                continue
            # Strictly greater keeps the lowest robot id among equal bids (sorted above).
            if slot not in best or price > best[slot][0]:
                best[slot] = (price, robot)
        winners: dict[int, int] = {}
        for slot, (price, robot) in sorted(best.items()):
            previous = int(self.owner[slot])
            if previous >= 0:
                self.assignment[previous] = -1
            self.owner[slot] = robot
            self.assignment[robot] = slot
            self.prices[slot] = price
            winners[slot] = robot
        self.rounds += 1
        return winners

    def remove_bidder(
        self, robot: int, capacities: Sequence[int] | np.ndarray | None = None
    ) -> None:
        """Drop a robot that vanished: free its slot and shrink the slots to match.

        Args:
            robot: id of the robot to remove (removing it twice does nothing).
            capacities: (K,) new capacities summing to the number of robots left;
                by default :func:`shrink_capacities` of the current ones.
        """
        robot = int(robot)
        if not 0 <= robot < self.assignment.size:
            raise ValueError(f"unknown robot {robot} (there are {self.assignment.size})")
        if not self.active[robot]:
            return
        slot = int(self.assignment[robot])
        if slot >= 0:
            self.owner[slot] = -1
            self.assignment[robot] = -1
        self.active[robot] = False
        n_active = int(self.active.sum())
        if capacities is None:
            capacities = shrink_capacities(self.capacities, n_active)
        self.resize(capacities)

    def resize(self, capacities: Sequence[int] | np.ndarray) -> None:
        """Reduce each subgroup's slots to the given capacities.

        Within a subgroup, free slots are dropped first (highest index first), then
        held slots of lowest price, whose holders become unassigned and bid again.
        Dropping slots can only lower a robot's best alternative, so the
        eps-complementary slackness of the holders that stay is kept, and with it the
        N*eps bound at the end.  Capacities can only go down: a new slot would need a
        price that keeps that condition, which depends on benefits this state does
        not hold.

        Args:
            capacities: (K,) ints, each <= the current capacity, summing to the
                number of active robots.
        """
        caps = _as_capacities(capacities)
        current = self.capacities
        if caps.size != self.n_groups:
            raise ValueError(f"expected {self.n_groups} capacities, got {caps.size}")
        if np.any(caps > current):
            raise ValueError(
                f"capacities can only shrink: {caps.tolist()} exceeds {current.tolist()}"
            )
        n_active = int(self.active.sum())
        if int(caps.sum()) != n_active:
            raise ValueError(
                f"capacities sum to {int(caps.sum())}, but {n_active} robots are still active"
            )
        keep = np.ones(self.slot_group.size, dtype=bool)
        for k in range(self.n_groups):
            excess = int(current[k] - caps[k])
            if excess == 0:
                continue
            slots = np.flatnonzero(self.slot_group == k)
            free = slots[self.owner[slots] < 0][::-1]
            held = slots[self.owner[slots] >= 0]
            held = held[np.argsort(self.prices[held], kind="stable")]
            drop = np.concatenate([free, held])[:excess]
            for slot in drop:
                holder = int(self.owner[slot])
                if holder >= 0:
                    self.assignment[holder] = -1
            keep[drop] = False
        new_index = np.cumsum(keep) - 1
        held_robots = np.flatnonzero(self.assignment >= 0)
        self.assignment[held_robots] = new_index[self.assignment[held_robots]]
        self.slot_group = self.slot_group[keep]
        self.prices = self.prices[keep]
        self.owner = self.owner[keep]


def eps_schedule(eps: float, eps_start: float | None, factor: float = 5.0) -> list[float]:
    """The phases of epsilon-scaling: eps_start, eps_start/factor, ..., ending at eps.

    With identical slots, a contested subgroup makes every bid raise a price by only
    about eps (the second-best slot is the same subgroup's next one), so a plain
    forward auction needs (benefit range)/eps rounds: thousands for eps = 0.01 m^2.
    Starting with a coarse increment and keeping the prices from phase to phase
    (Bertsekas' epsilon-scaling) needs a few rounds per phase; the last phase, at
    ``eps``, keeps the bound of N * eps from the optimum.
    """
    out: list[float] = []
    e = eps if eps_start is None else max(float(eps_start), eps)
    while e > eps * (1.0 + 1e-9):
        out.append(e)
        e /= factor
    out.append(eps)
    return out


def auction_phases(eps: float, eps_start: float | None, n: int) -> list[tuple[float, int | None]]:
    """The phases (increment, round cap) an auction runs through; one list for the twin
    and the supervisor.

    First a plain forward auction at ``eps``, capped at 3 N rounds: it settles an easy
    split (robots already near their subgroups) in a few rounds.  If it does not finish,
    epsilon-scaling from ``eps_start`` (:func:`eps_schedule`), which bounds the rounds
    of a contested split.  Every phase after the first starts with all robots
    unassigned and the prices kept; a phase ends when every robot holds a slot.
    """
    if eps_start is None:
        return [(eps, None)]
    return [(eps, 3 * max(1, n))] + [(e, None) for e in eps_schedule(eps, eps_start)]


def eps_start_for(centres: np.ndarray, eps: float) -> float:
    """First epsilon-scaling increment for a split: a quarter of the largest squared
    distance between subgroup centres (the scale of the benefit differences)."""
    c = np.asarray(centres, dtype=float)
    d = c[:, None, :] - c[None, :, :]
    return max(eps, 0.25 * float(np.max(np.einsum("ijk,ijk->ij", d, d), initial=0.0)))


def run_rounds(
    state: AuctionState, benefit: np.ndarray, eps: float, max_rounds: int | None = None,
    eps_start: float | None = None,
) -> AuctionState:
    """Run Jacobi auction rounds in one process until done or ``max_rounds``.

    In each round every unassigned active robot i bids
    ``bid(slot_values(benefit[i], state.slot_group), state.prices, e)`` and the
    round is resolved with :meth:`AuctionState.resolve`; with ``eps_start`` the
    increment e follows :func:`eps_schedule` (every robot unassigned again at each
    new phase, prices kept).

    Args:
        state: the auction, modified in place.
        benefit: (N, K) benefit of robot i for subgroup k.
        eps: final bid increment, > 0.
        max_rounds: stop after this many rounds per phase (None: until done).
        eps_start: first increment of epsilon-scaling if the plain auction needs more
            than 3 N rounds (:func:`auction_phases`; None: a single phase at eps).

    Returns:
        ``state``.
    """
    eps = _check_eps(eps)
    b = _check_benefit(benefit, state.n_groups)
    if b.shape[0] != state.assignment.size:
        raise ValueError(
            f"benefit has {b.shape[0]} rows but the auction has {state.assignment.size} robots"
        )
    for phase, (e, cap) in enumerate(auction_phases(eps, eps_start, b.shape[0])):
        if phase:
            state.restart()
        if max_rounds is not None:
            cap = max_rounds if cap is None else min(cap, max_rounds)
        count = 0
        while not state.done() and (cap is None or count < cap):
            bids = {
                int(i): bid(slot_values(b[i], state.slot_group), state.prices, e)
                for i in state.unassigned()
            }
            state.resolve(bids)
            count += 1
        if phase == 0 and state.done():
            break  # the plain auction finished: already within N eps
    return state


def auction(benefit: np.ndarray, capacities: Sequence[int], eps: float) -> np.ndarray:
    """Assign N robots to K subgroups of fixed sizes, maximising total benefit.

    Forward auction on the slot-expanded problem (module docstring; docs/architecture.md,
    "Splits and merges"), built on :class:`AuctionState` and :func:`bid`, run in Jacobi
    rounds.

    Args:
        benefit: (N, K) finite benefit of robot i for subgroup k (for example
            :func:`split_benefit`).
        capacities: (K,) non-negative ints n_k with sum N.
        eps: bid increment, > 0.  The total benefit is within N*eps of the optimum;
            with integer benefits and eps < 1/N it is optimal.  The number of rounds
            grows like S * (benefit range) / eps.

    Returns:
        (N,) int subgroup index of each robot; subgroup k receives exactly n_k.

    Raises:
        ValueError: wrong shapes, capacities that are negative, non-integer or do not
            sum to N, non-finite benefit, eps <= 0.
    """
    caps = _as_capacities(capacities)
    b = _check_benefit(benefit, caps.size)
    eps = _check_eps(eps)
    n = b.shape[0]
    if int(caps.sum()) != n:
        raise ValueError(f"capacities sum to {int(caps.sum())}, but benefit has {n} rows")
    state = AuctionState.initial(caps, n)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    # While a slot is still free (price 0), no bid exceeds range + eps and each round
    # raises some price by >= eps: this bounds the rounds; past it something is wrong.
    spread = float(b.max() - b.min())
    bound = n * (math.ceil(spread / eps) + 2) + 1
    run_rounds(state, b, eps, max_rounds=bound, eps_start=max(eps, spread / 4))
    if not state.done():
        raise RuntimeError(f"auction did not finish within its bound of {bound} rounds")
    return state.groups()


# --------------------------------------------------------------------------- split helpers


def stochastic_split(
    n: int, capacities: Sequence[int] | np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Stochastic split rule (paper Sec. VI-B): robot i joins k with probability n_k/N.

    Each robot draws independently, with no communication; the subgroup sizes are
    therefore random (multinomial with mean n * n_k / N) and *not* guaranteed to equal
    the capacities.

    Args:
        n: number of robots drawing.
        capacities: (K,) non-negative ints n_k with a positive sum N (normally N = n).
        rng: the source of randomness.

    Returns:
        (n,) int subgroup index of each robot.
    """
    caps = _as_capacities(capacities)
    n = int(n)
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    total = int(caps.sum())
    if total <= 0:
        raise ValueError("capacities must have a positive sum")
    return rng.choice(caps.size, size=n, p=caps / total).astype(np.int64)


def split_benefit(positions: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """Benefit of each robot for each subgroup: minus the squared distance to its centre.

    docs/architecture.md, "Splits and merges".  Maximising the total benefit minimises the
    sum of squared distances the robots travel to their subgroups' desired centres.

    Args:
        positions: (N, 2) robot positions q_i (m).
        centres: (K, 2) desired subgroup centres mu_k (m), e.g. ``split_goals(x)[:, :2]``.

    Returns:
        (N, K) benefit, -|q_i - mu_k|^2 (m^2).
    """
    q = np.asarray(positions, dtype=float)
    c = np.asarray(centres, dtype=float)
    if q.ndim != 2 or q.shape[1] != 2 or c.ndim != 2 or c.shape[1] != 2:
        raise ValueError(
            f"positions and centres must be (N, 2) and (K, 2), got {q.shape}, {c.shape}"
        )
    diff = q[:, None, :] - c[None, :, :]
    return -np.einsum("nkd,nkd->nk", diff, diff)


def half_capacities(n: int, k: int = 2) -> np.ndarray:
    """n robots split as evenly as possible into k subgroups, larger first.

    Returns:
        (k,) ints summing to n, e.g. ``half_capacities(7) == [4, 3]``.
    """
    n, k = int(n), int(k)
    if n < 0 or k < 1:
        raise ValueError(f"need n >= 0 and k >= 1, got n={n}, k={k}")
    base, extra = divmod(n, k)
    return np.array([base + (1 if j < extra else 0) for j in range(k)], dtype=np.int64)


def split_goals(x: np.ndarray, n: int, k: int = 2) -> np.ndarray:
    """Desired abstract states of k subgroups after a split (paper Sec. VI).

    Each subgroup keeps the group's shape (theta, s1, s2): "shapes identical to the
    original shape but each with half the number of robots".  The centres lie on
    the major axis e = (cos theta, sin theta), spaced 2 sqrt(s1) apart and symmetric
    about mu: for k = 2 at mu -+ sqrt(s1) e.  With that spacing the subgroups'
    1-sigma ellipses (semi-major axis sqrt(s1), docs/math.md section 1) touch end to end
    and do not overlap.

    Args:
        x: (5,) abstract state (mu1, mu2, theta, s1, s2) of the group, s1 >= s2 > 0.
        n: number of robots in the group; each subgroup needs at least one (the
            abstract state of a subgroup is only well defined with >= 3, docs/math.md
            section 1; that is the caller's choice of when to split).
        k: number of subgroups, >= 1.

    Returns:
        (k, 5) desired abstract states, ordered along +e.
    """
    x = np.asarray(x, dtype=float)
    if x.shape != (5,) or not np.all(np.isfinite(x)):
        raise ValueError(f"x must be a finite (5,) abstract state, got {x!r}")
    if x[3] < x[4] or x[4] <= 0.0:
        raise ValueError(f"need s1 >= s2 > 0, got s1={x[3]}, s2={x[4]}")
    n, k = int(n), int(k)
    if k < 1 or n < k:
        raise ValueError(f"need 1 <= k <= n, got n={n}, k={k}")
    e = np.array([math.cos(x[2]), math.sin(x[2])])
    offsets = (np.arange(k) - (k - 1) / 2.0) * 2.0 * math.sqrt(x[3])
    goals = np.tile(x, (k, 1))
    goals[:, :2] = x[:2] + offsets[:, None] * e
    return goals


def stochastic_choice(probs: np.ndarray, seed: int, robot: int) -> int:
    """One robot's draw of the stochastic split rule [ref. 20]: subgroup k with
    probability probs[k], from a generator of its own (seed, robot), so the agent
    process and the twin draw the same subgroup with no message exchanged."""
    p = np.asarray(probs, dtype=float)
    rng = np.random.default_rng([int(seed), int(robot), 11])
    return int(rng.choice(p.size, p=p / p.sum()))


#: Rounds in one phase of a distributed auction before it gives up (the rest are placed).
MAX_ROUNDS = 500


class AuctionRounds:
    """The supervisor's side of a split auction run as rounds of request and reply
    (docs/architecture.md, "Splits"): one object for the process and the twin.

    Each round, :meth:`request` gives the query the robots answer (the prices of the
    slots, for the unassigned to bid on: :func:`bid`); :meth:`replies` resolves the
    round with the answers.  A member that does not answer within the round is out:
    its slot is freed and the capacities shrink (:meth:`AuctionState.remove_bidder`).
    The phases are those of :func:`auction_phases`.  When :attr:`finished`,
    :meth:`result` gives the subgroups; robots the auction could not place (out of
    rounds) join the subgroup with room, in order, so that no robot is stranded.

    Args:
        auction: the auction's id (replies to other auctions are ignored).
        group: the group being split.
        members: (N,) robot ids, in order.
        capacities: (K,) robots per subgroup.
        centres: (K, 2) centre of each subgroup's first goal.
        eps: the final bid increment.
    """

    def __init__(self, auction: int, group: int, members, capacities, centres,
                 eps: float) -> None:
        self.auction, self.group = int(auction), int(group)
        self.members = [int(r) for r in members]
        self.index = {r: i for i, r in enumerate(self.members)}
        self.capacities = _as_capacities(capacities)
        self.centres = np.asarray(centres, dtype=float)
        self.state = AuctionState.initial(self.capacities, len(self.members))
        self.phases = auction_phases(eps, eps_start_for(self.centres, eps), len(self.members))
        self.phase = 0
        self.phase_rounds = 0
        self.messages = 0
        self.out: list[int] = []
        self.finished = False
        self._advance()

    def _cap(self) -> int:
        cap = self.phases[self.phase][1]
        return MAX_ROUNDS if cap is None else cap

    def _advance(self) -> None:
        """Move to the next phase, or finish, when the current phase has ended."""
        st = self.state
        while True:
            if not st.done() and self.phase_rounds < self._cap() and st.active.any():
                return  # the phase goes on
            done = st.done()
            if (self.phase == 0 and done) or (self.phase > 0 and not done) or \
                    self.phase == len(self.phases) - 1:
                self.finished = True
                return
            self.phase += 1
            self.phase_rounds = 0
            st.restart()

    def request(self, wire_request) -> dict | None:
        """The next round's request, built by ``wire_request(auction, round, group,
        members, unassigned, centres, slot_group, prices, eps)``; None when finished."""
        if self.finished:
            return None
        st, m = self.state, self.members
        return wire_request(self.auction, st.rounds, self.group,
                            [m[i] for i in np.flatnonzero(st.active)],
                            [m[i] for i in st.unassigned()], self.centres.tolist(),
                            st.slot_group.tolist(), st.prices.tolist(),
                            self.phases[self.phase][0])

    def replies(self, replies: list[dict]) -> None:
        """Resolve the round with its replies (maps with ``id``, ``auction``, ``round``,
        ``slot``, ``bid``; those of another auction or round are ignored)."""
        st = self.state
        active = [self.members[i] for i in np.flatnonzero(st.active)]
        self.messages += 1 + len(replies)
        answered: set[int] = set()
        bids: dict[int, tuple[int, float]] = {}
        for rep in replies:
            rid = rep.get("id")
            if rep.get("auction") != self.auction or rep.get("round") != st.rounds or \
                    rid not in self.index:
                continue
            answered.add(rid)
            slot, price = rep.get("slot"), rep.get("bid")
            if isinstance(slot, int) and 0 <= slot < st.prices.size and \
                    isinstance(price, (int, float)) and math.isfinite(price):
                bids[self.index[rid]] = (slot, float(price))
        # resolve the bids against the slots they were made for, then drop the members
        # silent within the deadline (that renumbers the slots)
        st.resolve(bids)
        for rid in active:
            if rid not in answered:
                st.remove_bidder(self.index[rid])
                self.out.append(rid)
        self.phase_rounds += 1
        self._advance()

    def result(self) -> tuple[list[list[int]], dict]:
        """(robot ids of each subgroup, stats {rounds, messages, out, unfinished})."""
        st = self.state
        groups = st.groups()
        parts = [[self.members[i] for i in np.flatnonzero(groups == k)]
                 for k in range(len(self.capacities))]
        unassigned = [self.members[i] for i in st.unassigned()]
        for rid in unassigned:  # never strand a robot
            k = int(np.argmin([len(p) - c for p, c in zip(parts, self.capacities,
                                                            strict=True)]))
            parts[k].append(rid)
        return parts, {"rounds": st.rounds, "messages": self.messages, "out": list(self.out),
                       "unfinished": unassigned}
