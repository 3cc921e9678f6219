"""The real robot (docs/method.md §7): target detection, camera sources, the serial motor driver and its
protocol, a simulated firmware on a pseudo-terminal, safety rules, the command (`command.py`),
the hardware or its stand-ins (`backends.py`), the host loop's episodes (`runner.py`) and the
session that runs them as the epochs of an experiment (`session.py`).

Modules are imported on use (`ipk_jax.robot.runner`, `.detection`, ...), so that importing the
package stays cheap."""
