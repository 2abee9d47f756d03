"""Checks of the XSens MTi: the baud rate it answers at (and, when it does not answer at the one
given, the rate it does answer at), what it says it is, the output configuration it has stored,
and the rate it really streams at, measured from its own sample clock.

Config-state requests only (GoToConfig, ReqDID, ReqProductCode, ReqFWRev, and
SetOutputConfiguration without data, which asks for the stored configuration and changes
nothing), then GoToMeasurement for a second of samples. The MTi is left in config mode;
`hexbot run` and `hexbot imu` configure it and start it measuring themselves.
"""

from __future__ import annotations

import struct
import time

from hexbot.doctor.verdict import Verdict, fail, ok, warn
from hexbot.drivers.xbus import OUTPUTS, Mid
from hexbot.drivers.xsens import EVERY_SAMPLE, XsensMTi, max_rate
from hexbot.errors import BusError, HexbotError

PROBE_BAUDRATES = (115_200, 921_600, 460_800, 230_400, 2_000_000, 57_600, 38_400, 19_200, 9_600)
"""Baud rates an MTi 10/100-series can be set to (Xsens's MT Low-Level Communication Protocol
document lists these among its baud rate codes), the factory 115200 first."""

ANSWER_TIMEOUT = 1.0  # s for GoToConfig at the rate given
PROBE_TIMEOUT = 0.4  # s for GoToConfig at each other rate: an MTi answers within a few ms
SAMPLE_WINDOW = 1.0  # s of stream read to measure the sample rate
TICKS_PER_SECOND = 10_000  # SampleTimeFine
RATE_TOLERANCE = 0.05  # measured rate within 5 % of the configured one
RUN_RATE = 100  # Hz: hexbot run's default --imu-rate


def open_mti(port: str, baudrate: int, timeout: float = ANSWER_TIMEOUT) -> XsensMTi | None:
    """The MTi on `port` at `baudrate`, in config mode; None if it does not acknowledge GoToConfig."""
    mti = XsensMTi(port, baudrate, config_timeout=timeout, retries=1)
    mti.open()
    try:
        mti.go_to_config()
    except BusError:
        mti.close()
        return None
    return mti


def check_baudrate(port: str, baudrate: int) -> tuple[Verdict, XsensMTi | None]:
    """Whether the MTi answers at `baudrate`; if not, the first of PROBE_BAUDRATES it answers at.

    A UART at the wrong rate reads garbage: no frame is valid, the device sees no GoToConfig.
    Returns the verdict and the MTi, open in config mode (at the rate it answered), or None.
    """
    check = "imu baud rate"
    mti = open_mti(port, baudrate)
    if mti is not None:
        return ok(check, f"the MTi answers at {baudrate} baud"), mti
    for other in PROBE_BAUDRATES:
        if other == baudrate:
            continue
        mti = open_mti(port, other, PROBE_TIMEOUT)
        if mti is not None:
            return fail(check, f"no answer at {baudrate} baud; the MTi answers at {other} baud",
                        f"pass --imu-baudrate {other} to hexbot run and hexbot doctor "
                        f"(--baudrate {other} to hexbot imu)"), mti
    tried = ", ".join(str(r) for r in PROBE_BAUDRATES if r != baudrate)
    return fail(check, f"no answer at {baudrate} baud, nor at {tried}",
                f"check the MTi's power and cable, and that {port} is its port (ls -l /dev/serial/by-id/); "
                "a rate not tried here: --imu-baudrate N"), None


def check_identity(mti: XsensMTi) -> Verdict:
    """Device id, product code and firmware: what the MTi says it is."""
    check = "imu identity"
    try:
        info = mti.read_info()
    except HexbotError as e:
        return fail(check, str(e), "power-cycle the MTi")
    text = f"{info.product_code}, device id {info.device_id:08X}, firmware {info.firmware}"
    if not info.product_code.startswith("MTi-"):
        return warn(check, text + ": not an MTi 10/100-series product code", None)
    return ok(check, text)


def check_configuration(mti: XsensMTi, baudrate: int) -> tuple[Verdict, int | None]:
    """The outputs the MTi has stored (what it streams at power-up), and whether its baud rate
    carries hexbot's outputs at the run's rate. Returns the verdict and the stored stream rate."""
    check = "imu configuration"
    try:
        data = mti.request(Mid.SET_OUTPUT_CONFIGURATION).data  # no data: asks, sets nothing
    except HexbotError as e:
        return fail(check, str(e), "power-cycle the MTi"), None
    pairs = list(struct.iter_unpack(">HH", data[: len(data) // 4 * 4]))
    rates = [f for _, f in pairs if f not in (0, EVERY_SAMPLE)]
    stored_rate = max(rates) if rates else None
    text = "stored outputs " + (", ".join(_describe_output(i, f) for i, f in pairs) or "none")
    best = max_rate(baudrate)
    text += f"; at {baudrate} baud hexbot can stream up to {best or 0} Hz"
    if best is None or best < RUN_RATE:
        return warn(check, text + f", below hexbot run's {RUN_RATE} Hz", "set the MTi to 921600 baud (Xsens MT "
                    "Manager, Device Settings) and pass --imu-baudrate 921600"), stored_rate
    return ok(check, text + " (hexbot run sets its own outputs at start)"), stored_rate


def check_sample_rate(mti: XsensMTi, stored_rate: int | None) -> Verdict:
    """GoToMeasurement with the stored configuration, read SAMPLE_WINDOW seconds, and measure the
    rate from SampleTimeFine (the device's clock, not this computer's arrival times)."""
    check = "imu sample rate"
    try:
        mti.start()
        samples = []
        end = time.monotonic() + SAMPLE_WINDOW
        while time.monotonic() < end:
            sample = mti.read(timeout=max(0.0, end - time.monotonic()))
            if sample is not None and sample.sample_time_fine is not None:
                samples.append(sample)
        stats = mti.stats
        mti.stop()
    except HexbotError as e:
        return fail(check, str(e), "power-cycle the MTi")
    if len(samples) < 2:
        return fail(check, f"{len(samples)} samples with a sample time in {SAMPLE_WINDOW:g} s of measurement",
                    f"hexbot imu --port {mti.port} --baudrate {mti.baudrate} (it sets hexbot's outputs, "
                    "the sample time among them)")
    span = (samples[-1].sample_time_fine - samples[0].sample_time_fine) % 2**32 / TICKS_PER_SECOND
    rate = (len(samples) - 1) / span if span > 0 else float("inf")
    text = f"{rate:.1f} Hz measured over {len(samples)} samples (device clock), {stats.dropped} dropped"
    if stored_rate and abs(rate - stored_rate) > RATE_TOLERANCE * stored_rate:
        return warn(check, text + f", not the {stored_rate} Hz configured", "check the baud rate carries it")
    if stats.dropped:
        return warn(check, text, "a lower rate or a higher baud rate (--imu-rate, --imu-baudrate)")
    return ok(check, text)


def _describe_output(identifier: int, frequency: int) -> str:
    output = OUTPUTS.get(identifier & 0xFFF0)
    name = output.name if output else f"0x{identifier:04X}"
    return f"{name} {'every sample' if frequency in (0, EVERY_SAMPLE) else f'{frequency} Hz'}"
