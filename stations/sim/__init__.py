"""A physical simulator of the gimbal and its IMUs, behind the real byte protocols.

The fake Maestro parses the real Maestro commands and the fake IMUs print real lines or frames, served
through the pyserial URL scheme ``linecalsim://<world>/<device>`` (module ``protocol_linecalsim``) or
over a pty, so the station's real drivers run unchanged.
"""
