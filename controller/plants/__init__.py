"""One control program per plant, found by name: ``controller/plants/<plant>.py``.

See :class:`controller.app.ControlPlant` for what each module provides.
"""
