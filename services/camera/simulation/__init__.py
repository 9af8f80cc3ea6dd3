"""The simulated stereo scene (a simulator, named as such): procedural humans doing scripted HRC
scenarios, or replayed Human3.6M motion, in the robot cell (cell frame = robot base frame, z up; the camera
service's SimBackend places the cell in the world at its robot_base)."""
from services.camera.simulation.scenario import SCENARIOS, HumanScript, Phase, Scenario, get_scenario
from services.camera.simulation.scene import Scene, SimHuman, build_scene

__all__ = ["SCENARIOS", "HumanScript", "Phase", "Scenario", "Scene", "SimHuman", "build_scene", "get_scenario"]
