"""Control-point LDDMM tracking of mesh vertices through a mask sequence."""

from bladder4d.tracking.attachments import ATTACHMENTS, Target
from bladder4d.tracking.register import Registration, register
from bladder4d.tracking.shooting import hamiltonian, hamiltonian_rhs, shoot

__all__ = ["ATTACHMENTS", "Registration", "Target", "hamiltonian", "hamiltonian_rhs",
           "register", "shoot"]
