"""Servo calibration: the session (session.py) from the reference pose (reference.py), the results
it asks again as likely slips (slips.py), writing the robot file (robot_file.py), checking the
robot against it (check.py), the servos' EEPROM settings and IDs (eeprom.py), and the unattended
form of the session (answers.py).

The `hexbot calibrate` and `hexbot servo` commands are in hexbot/cli/calibrate.py and
hexbot/cli/servo.py; nothing in this package prompts.
"""
