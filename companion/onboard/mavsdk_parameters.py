"""``MavsdkLink``'s parameters and fence: the param plugin and the mission protocol.

``read_param`` / ``set_param`` go through MAVSDK's param plugin in each parameter's own type;
``upload_fence`` / ``download_fence`` through the mission_raw plugin
(MAV_MISSION_TYPE_FENCE), for ``companion.onboard.autopilot_fence``.

Locking: every method runs on the caller's thread and waits for its coroutine on MAVSDK's
loop (``_call``); none reads or changes the vehicle state (links change it only through
``VehicleState.take_*``), and the mission_raw plugin is made once, on first use.
"""

from __future__ import annotations

from collections.abc import Coroutine, Sequence
from typing import TYPE_CHECKING, Any, TypeVar

from companion.onboard.link import MAV, MissionItem
from swarm_common.mission import mission_item

T = TypeVar("T")


class ParametersAndFence:
    """``MavsdkLink``'s parameter access and fence upload and download."""

    if TYPE_CHECKING:  # what this part uses of the link
        _system: Any
        _param: Any
        _mission_raw: Any

        def _call(
            self, what: str, coro: Coroutine[Any, Any, T], timeout: float | None = None
        ) -> T: ...

        def _require(self) -> None: ...

    def read_param(self, name: str) -> float:
        """A parameter's value through the param plugin (float, else int)."""
        self._require()
        return self._call(f"get {name}", self._get_param(name))[0]

    def set_param(self, name: str, value: float) -> float:
        """Set a parameter in its own type (the param plugin waits for the autopilot's
        PARAM_VALUE), then read it back; returns the value the autopilot holds."""
        self._require()

        async def set_and_read() -> float:
            from mavsdk.plugins.param import ParamError, ParamResult

            _, is_int = await self._get_param(name)
            try:
                if is_int:
                    await self._param.set_param_int(name, round(value))
                else:
                    await self._param.set_param_float(name, float(value))
            except ParamError as err:
                # ArduCopter 4.7 confirms a PARAM_SET of FENCE_ACTION (INT8) with a REAL32
                # PARAM_VALUE, which MAVSDK calls WRONG_TYPE: the value read back judges.
                if err.result not in (ParamResult.WRONG_TYPE, ParamResult.TYPE_MISMATCH):
                    raise
            return (await self._get_param(name))[0]

        return self._call(f"set {name}", set_and_read())

    async def _get_param(self, name: str) -> tuple[float, bool]:
        """(value, is an integer parameter): MAVSDK's typed getters, float first."""
        from mavsdk.plugins.param import ParamError, ParamResult

        try:
            return float(await self._param.get_param_float(name)), False
        except ParamError as err:
            if err.result not in (ParamResult.WRONG_TYPE, ParamResult.TYPE_MISMATCH):
                raise
        return float(await self._param.get_param_int(name)), True

    def upload_fence(self, items: Sequence[MissionItem]) -> None:
        """The fence items through MAVSDK's mission_raw plugin (``upload_geofence``: the
        mission protocol with MAV_MISSION_TYPE_FENCE)."""
        from mavsdk.plugins.mission_raw import MissionItem as RawItem

        raw = [
            RawItem(
                seq=i,
                frame=it.frame,
                command=it.command,
                current=0,
                autocontinue=0,
                param1=it.param1,
                param2=it.param2,
                param3=it.param3,
                param4=it.param4,
                x=it.x,
                y=it.y,
                z=it.z,
                mission_type=MAV.MAV_MISSION_TYPE_FENCE,
            )
            for i, it in enumerate(items)
        ]
        self._call("upload_geofence", self._mission().upload_geofence(raw))

    def download_fence(self) -> list[MissionItem]:
        """The fence the autopilot holds (mission_raw ``download_geofence``)."""
        raw = self._call("download_geofence", self._mission().download_geofence())
        return [mission_item(r) for r in raw]

    def _mission(self) -> Any:
        """The mission_raw plugin, made on first use."""
        self._require()
        if self._mission_raw is None:
            from mavsdk.asyncio.plugins.mission_raw import MissionRawAsync

            self._mission_raw = MissionRawAsync(self._system)
        return self._mission_raw
