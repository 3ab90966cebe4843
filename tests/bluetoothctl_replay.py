"""Answers like BlueZ 5.66's bluetoothctl, from its recorded wording, for a box without a radio.

There is no Bluetooth adapter or bluetoothd where the tests run, so this stands in for the
program (not for the code under test): it reads commands on stdin and prints the lines bluetoothctl
printed for them on a Raspberry Pi 4 pairing a Wii Remote, prompt and colour codes included.
Scenario from $BTCTL_SCENARIO: ok, pair-refused, no-remote, no-adapter, asleep; commands go to
$BTCTL_LOG when set.
"""

import os
import sys
import time

ADDRESS = "00:1F:32:B3:7A:11"
PROMPT = "\x1b[0;94m[bluetooth]\x1b[0m# "
scenario = os.environ.get("BTCTL_SCENARIO", "ok")
record = open(os.environ["BTCTL_LOG"], "a") if os.environ.get("BTCTL_LOG") else None


def say(*lines: str) -> None:
    for line in lines:
        sys.stdout.write("\r\x1b[K" + line + "\n")
    sys.stdout.write(PROMPT)
    sys.stdout.flush()


args = [a for a in sys.argv[1:] if not a.startswith("--") and not a.isdigit()]
if args[:1] == ["connect"]:  # one-shot: bluetoothctl --timeout 8 connect ADDRESS
    if record:
        record.write(" ".join(args) + "\n")
    print(f"Attempting to connect to {args[1]}")
    print("Failed to connect: org.bluez.Error.Failed br-connection-page-timeout" if scenario == "asleep"
          else "Connection successful")
    sys.exit(0)
say("Agent registered", "[CHG] Controller DC:A6:32:01:02:03 Pairable: yes")
for raw in sys.stdin:
    command = raw.strip()
    if record:
        record.write(command + "\n")
        record.flush()
    if command == "quit":
        break
    if command == "power on":
        say("No default controller available" if scenario == "no-adapter" else "Changing power on succeeded")
    elif command.startswith("agent"):
        say("Agent is already registered")
    elif command == "default-agent":
        say("Default agent request successful")
    elif command == "scan on":
        say("Discovery started", "[CHG] Controller DC:A6:32:01:02:03 Discovering: yes",
            "[\x1b[0;92mNEW\x1b[0m] Device 5C:F3:70:8A:00:01 5C-F3-70-8A-00-01")
        if scenario != "no-remote":
            time.sleep(0.2)
            say(f"[\x1b[0;92mNEW\x1b[0m] Device {ADDRESS} Nintendo RVL-CNT-01-TR")
    elif command == "scan off":
        say("Discovery stopped")
    elif command.startswith("pair "):
        say(f"Attempting to pair with {ADDRESS}")
        if scenario == "pair-refused":
            say("Failed to pair: org.bluez.Error.AuthenticationFailed")
        else:
            say(f"[CHG] Device {ADDRESS} Connected: yes", f"[CHG] Device {ADDRESS} Paired: yes", "Pairing successful")
    elif command.startswith("trust "):
        say(f"[CHG] Device {ADDRESS} Trusted: yes", f"Changing {ADDRESS} trust succeeded")
    elif command.startswith("connect "):
        say(f"Attempting to connect to {ADDRESS}")
        if scenario == "asleep":
            say("Failed to connect: org.bluez.Error.Failed br-connection-page-timeout")
        else:
            say(f"[CHG] Device {ADDRESS} Connected: yes", "Connection successful")
    else:
        say(f"Invalid command in menu main: {command}")
