"""What a robot knows of the others: the latest state of each, and the silent bodies.

Rows are plain tuples keyed by robot id (an update is one dict store);
:meth:`NeighbourTable.snapshot` builds the arrays the control tick needs.

A row is live, ``GONE`` (its liveliness token went: a static obstacle, kept when this
robot moves to other cells, since nobody may tell it again) or ``BODY`` (sure: the token
has been gone long enough, :class:`swarm.nodes.bodies.GoneTracker`, or the observer's list
says so).  A newer state makes any row live again.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable

from swarm.core.tick import NO_NEIGHBOURS, Neighbours

__all__ = ["NeighbourTable"]


class NeighbourTable:
    """Latest state of every other robot this robot hears, keyed by id."""

    LIVE, GONE, BODY = 0, 1, 2

    def __init__(self, own_id: int) -> None:
        self.own_id = own_id
        # id -> (px, py, ux, uy, t_ns, LIVE | GONE | BODY, group)
        self._rows: dict[int, tuple[float, float, float, float, int, int, int]] = {}
        # id -> t_ns of the state that said it left our cells: an older state that comes
        # after it (latency reorders) must not bring back a row nobody will clear, a
        # ghost whose margin grows with its silence
        self._left: dict[int, int] = {}

    @property
    def n(self) -> int:
        return len(self._rows)

    def __contains__(self, rid: int) -> bool:
        return rid in self._rows

    def row(self, rid: int) -> tuple[float, float, float, float, int, int, int] | None:
        return self._rows.get(rid)

    def update(self, rid: int, p, u, t_ns: int) -> None:
        self.update_fields((rid, 0, t_ns, p[0], p[1], u[0], u[1]))

    def update_fields(self, f: tuple) -> None:
        """Store a brief's fields ``(id, group, t_ns, px, py, ux, uy)``; a state older than
        the stored one is ignored (out of order).  The group decides whose clearance
        push counts (docs/math.md section 6)."""
        rid, t_ns = f[0], f[2]
        if rid == self.own_id:
            return
        old = self._rows.get(rid)
        if old is not None and t_ns <= old[4]:
            return
        if old is None and rid in self._left:
            if t_ns <= self._left[rid]:
                return  # older than the state that said it left
            del self._left[rid]
        self._rows[rid] = (f[3], f[4], f[5], f[6], t_ns, 0, f[1])

    def remove(self, rid: int, t_ns: int | None = None) -> None:
        """Forget a robot (it left the cells this robot listens to, said its state of
        ``t_ns``: older states of it that still come are ignored)."""
        row = self._rows.pop(rid, None)
        if t_ns is not None and (row is None or row[4] <= t_ns):
            self._left[rid] = max(t_ns, self._left.get(rid, t_ns))

    def prune_outside(self, inside: Callable[[tuple[float, float]], bool], now_ns: int,
                      keep_silent_ns: int, token_up: Callable[[int], bool] | None = None,
                      forget_silent_ns: int | None = None) -> None:
        """Forget every live robot whose last position fails ``inside(p)`` (it is out of
        the cells this robot hears), except one silent for ``keep_silent_ns``: it may be
        frozen where it stands, and it will not speak again to say so.  Such a row goes
        only once it has been silent for ``forget_silent_ns`` while its token is up
        (``token_up``): a live robot then, publishing in cells we do not hear (a frozen
        one loses its token with its lease).  Bodies and robots whose token went stay."""
        rows = self._rows
        drop = []
        for rid, row in rows.items():
            if row[5] != self.LIVE or inside(row[:2]):
                continue
            silent = now_ns - row[4]
            if silent < keep_silent_ns or (
                    forget_silent_ns is not None and silent >= forget_silent_ns and
                    token_up is not None and token_up(rid)):
                drop.append(rid)
        for rid in drop:
            del rows[rid]

    def forget_ghosts(self, now_ns: int, silent_ns: int, fresh_ns: int,
                      token_up: Callable[[int], bool]) -> list[int]:
        """Forget the live robots silent for ``silent_ns`` with their token up, while another
        live robot was heard within ``fresh_ns``: such a robot is alive and this robot
        hears the others, so it publishes in cells this robot does not hear (the state
        that said it left was lost).  Kept, its margin would grow with its silence.  A
        frozen robot is not one: its token lapses with its lease, shorter than
        ``silent_ns``.  Returns the ids forgotten."""
        newest = self.newest_live_ns()
        if newest is None or now_ns - newest > fresh_ns:
            return []
        ghosts = [rid for rid, row in self._rows.items()
                  if row[5] == self.LIVE and now_ns - row[4] >= silent_ns and token_up(rid)]
        for rid in ghosts:
            del self._rows[rid]
        return ghosts

    def silent(self, now_ns: int, silent_ns: int) -> tuple[str, ...]:
        """Ids (as strings, sorted) of the live rows silent for ``silent_ns``: the robots to
        ask about (:class:`swarm.nodes.base.AliveQuery`)."""
        return tuple(str(rid) for rid, row in sorted(self._rows.items())
                     if row[5] == self.LIVE and now_ns - row[4] >= silent_ns)

    def set_body(self, rid: int, px: float, py: float, t_ns: int) -> None:
        """A body the observer reports: a static obstacle at its last position, unless
        this robot holds a newer state of it."""
        if rid == self.own_id:
            return
        old = self._rows.get(rid)
        if old is None or old[4] <= t_ns:
            self._rows[rid] = (float(px), float(py), 0.0, 0.0, t_ns, self.BODY, -1)

    def mark_dead(self, rid: int) -> None:
        """Liveliness lost: the body stays where it stopped, as a static obstacle."""
        row = self._rows.get(rid)
        if row is not None and row[5] == self.LIVE:
            self._rows[rid] = (*row[:5], self.GONE, row[6])

    def mark_alive(self, rid: int) -> None:
        """Its token is back (after a hub restart every token goes and comes back): a
        robot whose token went is live again; a body stays one until it speaks."""
        row = self._rows.get(rid)
        if row is not None and row[5] == self.GONE:
            self._rows[rid] = (*row[:5], self.LIVE, row[6])

    def confirm_bodies(self, ids: Iterable[int]) -> None:
        """Rows of these robots (sure to be bodies) become bodies."""
        for rid in ids:
            row = self._rows.get(rid)
            if row is not None and row[5] != self.BODY:
                self._rows[rid] = (row[0], row[1], 0.0, 0.0, row[4], self.BODY, row[6])

    def bodies(self, gone_too: bool = False) -> list[tuple[int, float, float, int]]:
        """``(id, x, y, t_ns)`` of the rows that are bodies, and with ``gone_too`` of the
        rows whose token went (what the observer asks: it knows who holds a token)."""
        return [(rid, row[0], row[1], row[4]) for rid, row in sorted(self._rows.items())
                if row[5] == self.BODY or (gone_too and row[5] == self.GONE)]

    def newest_live_ns(self) -> int | None:
        """The newest ``t_ns`` of the live rows (None: no live row): how fresh the news of
        the robots around is."""
        best = None
        for r in self._rows.values():
            if r[5] == self.LIVE and (best is None or r[4] > best):
                best = r[4]
        return best

    def median_live_ns(self) -> int | None:
        """The median ``t_ns`` of the live rows (None: no live row): how old the news of the
        robots around is, as a rule."""
        ts = sorted(r[4] for r in self._rows.values() if r[5] == self.LIVE)
        return ts[(len(ts) - 1) // 2] if ts else None

    def snapshot(self, now_ns: int) -> Neighbours:
        """The neighbours (as lists, what the tick reads one by one).  Only a robot whose
        token went is static; a live robot, however long silent, is a moving body whose
        age grows the margin the safety rows keep from it (docs/math.md section 6, "Under
        any load")."""
        rows = self._rows
        if not rows:
            return NO_NEIGHBOURS
        vals = rows.values()
        return Neighbours(list(rows), [(r[0], r[1]) for r in vals],
                          [(r[2], r[3]) for r in vals], [(now_ns - r[4]) * 1e-9 for r in vals],
                          [r[5] != 0 for r in vals], [r[6] for r in vals])
