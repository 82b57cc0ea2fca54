"""quatd-rattlesnake: quatd as the time-dependent input transformation of Rattlesnake.

Rattlesnake (Sandia's open-source MIMO vibration controller, GPL-3.0-or-later) applies fixed
response and drive transformations; this distribution puts quatd's body → world correction
between its acquisition and its control, two ways (in process around any acquisition
backend, or reading a running ``quatd run``), and ships a rocking-table plant with its
scipy truth to show what that changes in Rattlesnake's own closed loop.
"""

__version__ = "0.1.0"
RATTLESNAKE_VERSION = "3.0.2"
