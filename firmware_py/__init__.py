"""tt1d firmware: 1D-trifocal-tensor visual homing for differential-drive robots.

Data flows one way: bearing frame -> tensor estimate -> control law -> supervisor
-> base driver, each cycle recorded. Units: m, rad, s (wheel speeds in rev/s).
"""

__version__ = "0.1.0"
