"""ABB IRC5 robots over RWS 1.0 (RobotWare's web services) and EGM (Externally Guided Motion).

`AbbRobot(config.robot, config.safety)` implements drivers.robot.Robot; the RAPID module it needs
and the controller settings are in drivers/abb/rapid/.
"""

from drivers.abb.driver import AbbRobot
from drivers.abb.egm import EgmClient, EgmFeedback
from drivers.abb.rws import Rws1Client, RwsClient, RwsError

__all__ = ["AbbRobot", "EgmClient", "EgmFeedback", "Rws1Client", "RwsClient", "RwsError"]
