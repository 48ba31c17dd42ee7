"""Every key expression of the swarm, concrete and wildcard, built here and nowhere else
(docs/wire.md).

Keys live under a prefix (default ``swarm``), so that several swarms share one network.
A robot's state is published under its cell of the floor (``--scope cells``) or plain
(``--scope all``); subscribers of every robot use :meth:`keys.robot_states`, which covers
both.  Pure: no Zenoh.
"""

from __future__ import annotations

__all__ = ["keys", "kind_of_key", "prefix_of_key", "id_of_key", "key_matches"]


class keys:  # noqa: N801 - a namespace of key-expression builders
    """Key expressions under a prefix.  Concrete keys name one sender's topic; the
    plural names are the wildcards subscribers use."""

    # -- robots -------------------------------------------------------------------------
    @staticmethod
    def robot_state(prefix: str, rid: int | str, cell: tuple[int, int] | None = None) -> str:
        """``{prefix}/robot/{id}/state``, or with a cell ``.../state/cell/{cx}/{cy}``."""
        base = f"{prefix}/robot/{rid}/state"
        return base if cell is None else f"{base}/cell/{cell[0]}/{cell[1]}"

    @staticmethod
    def robot_states(prefix: str) -> str:
        """Every robot's state, scoped by cell or not."""
        return f"{prefix}/robot/*/state/**"

    @staticmethod
    def one_robot_states(prefix: str, rid: int | str) -> str:
        """One robot's state, in any cell."""
        return f"{prefix}/robot/{rid}/state/**"

    @staticmethod
    def cell_states(prefix: str, cell: tuple[int, int]) -> str:
        """Every robot's state published in one cell."""
        return f"{prefix}/robot/*/state/cell/{cell[0]}/{cell[1]}"

    @staticmethod
    def robot_estimate(prefix: str, rid: int | str,
                       cell: tuple[int, int] | None = None) -> str:
        """``{prefix}/robot/{id}/estimate`` (with a cell ``.../estimate/cell/{cx}/{cy}``):
        a robot's estimate between its states (consensus mode, docs/consensus.md)."""
        base = f"{prefix}/robot/{rid}/estimate"
        return base if cell is None else f"{base}/cell/{cell[0]}/{cell[1]}"

    @staticmethod
    def robot_estimate_area(prefix: str, rid: int | str, area: tuple[int, int]) -> str:
        """``{prefix}/robot/{id}/estimate/area/{ax}/{ay}``: a robot's estimate when the
        estimator has cells of its own (``[estimator] cell_m``), in one of those."""
        return f"{prefix}/robot/{rid}/estimate/area/{area[0]}/{area[1]}"

    @staticmethod
    def area_estimates(prefix: str, area: tuple[int, int]) -> str:
        """Every robot's estimates published in one of the estimator's own cells."""
        return f"{prefix}/robot/*/estimate/area/{area[0]}/{area[1]}"

    @staticmethod
    def robot_estimates(prefix: str) -> str:
        """Every robot's estimate messages, scoped by cell or not."""
        return f"{prefix}/robot/*/estimate/**"

    @staticmethod
    def cell_updates(prefix: str, cell: tuple[int, int]) -> str:
        """Every robot's states and estimates published in one cell."""
        return f"{prefix}/robot/*/*/cell/{cell[0]}/{cell[1]}"

    @staticmethod
    def all_cell_updates(prefix: str) -> str:
        """Every robot's states and estimates in any cell (the right to read them all)."""
        return f"{prefix}/robot/*/*/cell/**"

    @staticmethod
    def robot_bid(prefix: str, rid: int | str) -> str:
        """A robot's queryable for the rounds of a split auction."""
        return f"{prefix}/robot/{rid}/bid"

    @staticmethod
    def robot_bids(prefix: str) -> str:
        return f"{prefix}/robot/*/bid"

    @staticmethod
    def robot_bodies(prefix: str, rid: int | str) -> str:
        """A robot's queryable: the bodies it holds (the observer asks when it starts)."""
        return f"{prefix}/robot/{rid}/bodies"

    @staticmethod
    def robots_bodies(prefix: str) -> str:
        return f"{prefix}/robot/*/bodies"

    @staticmethod
    def robot_event(prefix: str, rid: int | str) -> str:
        """A robot's own events (stuck, free again): under its own keys."""
        return f"{prefix}/robot/{rid}/event"

    @staticmethod
    def robot_any(prefix: str, rid: int | str) -> str:
        """Everything under one robot's keys (what that robot alone may publish)."""
        return f"{prefix}/robot/{rid}/**"

    # -- groups -------------------------------------------------------------------------
    @staticmethod
    def abstract(prefix: str, group: int | str) -> str:
        return f"{prefix}/group/{group}/abstract"

    @staticmethod
    def abstracts(prefix: str) -> str:
        return f"{prefix}/group/*/abstract"

    @staticmethod
    def goal(prefix: str, group: int | str) -> str:
        return f"{prefix}/group/{group}/goal"

    @staticmethod
    def goals(prefix: str) -> str:
        return f"{prefix}/group/*/goal"

    @staticmethod
    def members(prefix: str, group: int | str) -> str:
        return f"{prefix}/group/{group}/members"

    @staticmethod
    def all_members(prefix: str) -> str:
        return f"{prefix}/group/*/members"

    @staticmethod
    def trajectory(prefix: str, group: int | str) -> str:
        """A group's timed reference x_d(t) (docs/math.md section 12)."""
        return f"{prefix}/group/{group}/trajectory"

    @staticmethod
    def trajectories(prefix: str) -> str:
        return f"{prefix}/group/*/trajectory"

    @staticmethod
    def groups(prefix: str) -> str:
        """Every group's abstract state, goal, trajectory and membership."""
        return f"{prefix}/group/**"

    # -- the rest -----------------------------------------------------------------------
    @staticmethod
    def bodies(prefix: str) -> str:
        """The observer's list of silent bodies."""
        return f"{prefix}/bodies"

    @staticmethod
    def alive(prefix: str, role: str, rid: int | str) -> str:
        """A process's liveliness token."""
        return f"{prefix}/alive/{role}/{rid}"

    @staticmethod
    def alive_of(prefix: str, role: str) -> str:
        """Every liveliness token of one role."""
        return f"{prefix}/alive/{role}/*"

    @staticmethod
    def event(prefix: str, kind: str) -> str:
        return f"{prefix}/event/{kind}"

    @staticmethod
    def events(prefix: str) -> str:
        return f"{prefix}/event/*"

    @staticmethod
    def control(prefix: str, target: str) -> str:
        """Commands from the launcher to a process."""
        return f"{prefix}/control/{target}"

    # -- the hubs' clocks (outside every prefix: a hub serves every swarm it routes) --
    @staticmethod
    def hub_time(zid: str) -> str:
        """The queryable of one hub that answers with its clock (docs/security.md).  A
        verbatim chunk (``@swarm``): no subscriber's wildcard, ``{prefix}/**`` included,
        matches it."""
        return f"@swarm/hub/{zid}/time"

    @staticmethod
    def hub_times() -> str:
        """Every hub's clock queryable."""
        return "@swarm/hub/*/time"

    @staticmethod
    def everything(prefix: str) -> str:
        """Every key of the swarm (the recorder, the launcher)."""
        return f"{prefix}/**"


def _key_parts(key: str) -> list[str]:
    """The levels of a key, without the cell suffix of a scoped robot state
    (``.../robot/{id}/state/cell/{cx}/{cy}`` reads as ``.../robot/{id}/state``; an
    estimate's ``.../estimate/area/{ax}/{ay}`` likewise)."""
    parts = key.split("/")
    if len(parts) >= 7 and ((parts[-4] in ("state", "estimate") and parts[-3] == "cell")
                            or (parts[-4] == "estimate" and parts[-3] == "area")):
        return parts[:-3]
    return parts


def kind_of_key(key: str) -> str | None:
    """The message kind a key carries (None if it is not one of ours)."""
    parts = _key_parts(key)
    n = len(parts)
    if n >= 4 and parts[-3] == "robot" and parts[-1] == "state":
        return "robot_state"
    if n >= 4 and parts[-3] == "robot" and parts[-1] == "estimate":
        return "estimate"
    if n >= 4 and parts[-3] == "group" and parts[-1] in ("abstract", "goal", "members",
                                                          "trajectory"):
        return parts[-1]
    if n >= 3 and parts[-2] == "event":
        return "event"
    if n >= 4 and parts[-3] == "robot" and parts[-1] == "event":
        return "event"
    if n >= 3 and parts[-2] == "control":
        return "control"
    if n >= 2 and parts[-1] == "bodies" and not (n >= 4 and parts[-3] == "robot"):
        return "bodies"
    return None


_LEVELS = {"robot_state": 3, "estimate": 3, "abstract": 3, "goal": 3, "members": 3,
           "trajectory": 3, "bodies": 1}


def prefix_of_key(key: str) -> str | None:
    """The prefix of one of our keys (``lab/a/robot/3/state/cell/0/1`` -> ``lab/a``)."""
    kind = kind_of_key(key)
    if kind is None:
        return None
    parts = _key_parts(key)
    if kind == "event" and len(parts) >= 4 and parts[-3] == "robot":
        return "/".join(parts[:-3])  # a robot's own event
    return "/".join(parts[:-_LEVELS.get(kind, 2)])


def id_of_key(key: str) -> str:
    """The robot or group id a key names (``.../robot/3/state/cell/0/1`` -> ``"3"``;
    ``.../group/2/goal`` -> ``"2"``; ``.../robot/4/bid`` -> ``"4"``)."""
    parts = _key_parts(key)
    return parts[-2] if len(parts) >= 2 else ""


def key_matches(expr: str, key: str) -> bool:
    """Does the key expression ``expr`` (chunks, ``*`` one chunk, ``**`` any number)
    match the concrete ``key``?  The in-memory bus routes with it (Zenoh does its own)."""
    return _match(expr.split("/"), 0, key.split("/"), 0)


def _match(e: list[str], i: int, k: list[str], j: int) -> bool:
    while i < len(e):
        c = e[i]
        if c == "**":
            if i == len(e) - 1:
                return True
            return any(_match(e, i + 1, k, jj) for jj in range(j, len(k) + 1))
        if j >= len(k) or (c != "*" and c != k[j]):
            return False
        i += 1
        j += 1
    return j == len(k)
