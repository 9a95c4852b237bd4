"""Response models of ``GET /v1/robots`` with the fleet's view (docs/fleet.md): each robot with its
owner, the robots orphaned by a vanished instance, and the live instances."""

from __future__ import annotations

from pydantic import BaseModel, Field

from .api_models import RobotSummary

__all__ = ["FleetRobotSummary", "OrphanedRobot", "FleetRobotList"]


class FleetRobotSummary(RobotSummary):
    owner: str | None = Field(default=None, description="the fleet instance whose session runs the robot "
                                                         "(None: this service is not in a fleet)")
    local: bool = Field(default=True, description="the session runs in this instance (else read from its owner over Zenoh)")


class OrphanedRobot(BaseModel):
    id: str
    last_owner: str = Field(description="the instance whose tokens vanished")
    since_unix_s: float | None = Field(default=None, description="when its owner's token vanished (this instance's clock)")


class FleetRobotList(BaseModel):
    robots: list[FleetRobotSummary]
    instance: str | None = Field(default=None, description="this instance's name in the fleet (None: not in a fleet)")
    orphaned: list[OrphanedRobot] = Field(
        default_factory=list, description="robots whose owner's tokens vanished and that no instance owns yet: taken "
        "over by an instance with a matching --robots at the robot's next config message")
    instances: dict[str, list[str]] = Field(default_factory=dict, description="live instances -> their --robots filters")
