"""The real robot (SPEC §7): target detection, camera sources, the serial motor driver and its
protocol, a simulated firmware on a pseudo-terminal, safety rules and the host loop.

Modules are imported on use (`ipk_jax.robot.runner`, `.detection`, ...), so that importing the
package stays cheap."""
