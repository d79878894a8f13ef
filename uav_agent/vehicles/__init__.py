"""Vehicle backends for the UAV agent (see base.Vehicle)."""
from .base import CommandRefused, Vehicle, VehicleError, VehicleTimeout

__all__ = ["Vehicle", "VehicleError", "VehicleTimeout", "CommandRefused"]
