"""The CAN side of bilateral: the CANopen wire protocol, the virtual bus, drive setup."""
