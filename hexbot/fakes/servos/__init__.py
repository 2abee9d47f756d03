"""A bus of emulated Dynamixel AX-12A servos on a pseudo-terminal.

The real driver opens the pty's device path exactly as it opens /dev/ttyUSB0 and talks
Protocol 1.0 to it: `FF FF ID LEN INST PARAMS CHK` in, `FF FF ID LEN ERR PARAMS CHK` out.
Each servo keeps a 50-byte control table (hexbot.drivers.ax12 holds the facts); goal position,
moving speed and torque go to a plant (hexbot.fakes.plant) that owns the joint positions, and
READs of the present position, speed and `moving` come back from it.

What is emulated: PING, READ, WRITE, REG_WRITE + ACTION, SYNC_WRITE, broadcast (applied, never
answered), the status return level, checksum/range/angle-limit/instruction error bits, alarm
shutdown, in wire-time mode the delays of a 1 Mbps half-duplex bus, and, with an adapter
latency, how an FTDI USB-serial adapter's latency timer holds each answer. Not emulated:
FACTORY_RESET (answered with the instruction error, so a stray reset cannot wipe a test's
setup), wheel mode and the EEPROM lock. Writing a servo's ID register re-addresses it: it answers
the write under its new ID (as an AX-12A may, so the host's SDK sees a timeout) and from then
on only to the new ID; two servos sharing an ID garble each other's answers.

The modules, from the wire up:

    packets   Protocol 1.0 framing: the checksum, packet encoding, the parser that cuts the byte
              stream into instruction packets, a SYNC_WRITE split into its WRITEs
    servo     one AX-12A: its control table and what it does with an instruction packet
    timing    the wire time of a 1 Mbps half-duplex bus, for wire-time mode, and an FTDI
              adapter's latency timer (LatencyTimer)
    faults    the fault knobs (Faults) and the --fault grammar that schedules them (parse_fault)
    server    ServoEmulator: the servos on a pty, each packet to the servos it addresses, faults
              applied, answers sent

Faults can be switched on at run time (`Faults`) or scheduled from the command line
(`parse_fault`). `hexbot emulate servos` (hexbot/cli/emulate.py) serves until SIGINT/SIGTERM and prints the device path
first; `hexbot.fakes.process.EmulatorProcess("servos")` runs it in a child process.
"""
