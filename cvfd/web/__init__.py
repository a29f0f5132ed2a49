"""``cvfd web``: the farmer's dashboard in a browser.

- :mod:`~cvfd.web.farm`: what the dashboard knows of the farm (pure).
- :mod:`~cvfd.web.hub`: its Zenoh side (watching, asking, the farmer's actions).
- :mod:`~cvfd.web.app`: the web application (Starlette): page, live feed, login, actions.
- :mod:`~cvfd.web.config`: its options (``[web]``); :mod:`~cvfd.web.server`: running it.
"""

from cvfd.web.config import WebConfig, load_web_config
from cvfd.web.farm import FarmView
from cvfd.web.hub import ACTIONS, FarmHub
from cvfd.web.server import Dashboard

__all__ = ["ACTIONS", "Dashboard", "FarmHub", "FarmView", "WebConfig", "load_web_config"]
