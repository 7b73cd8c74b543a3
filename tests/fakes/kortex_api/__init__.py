"""A test double of Kinova's `kortex_api` (the 2.6 wheel's module layout), in-process, no sockets.

Only what `drivers.kortex` uses is here, under the real module, class and method names, with the real
signatures `Method(msg, deviceId=0, options=RouterClientSendOptions())` and the real units (degrees,
positions in [0, 360)). Behind the clients sits a simulated Gen3 (`kortex_api._sim.FakeGen3`) that tests
register for 127.0.0.1; it integrates commanded speeds and positions, takes injected faults, fires action
notifications and records every call in order.
"""
