/* hilcan FMI-LS-BUS network FMU: the types of the machine table.
 *
 * can_bridge/lsbus_fmu.py generates hc_lsbus_machine.h from the machine's mapping.toml
 * and DBC (one source of truth per fact): which DBC message and signal carries which
 * plant variable. hc_fmi3_lsbus.c reads those tables; it knows no machine by name.
 *
 * Copyright (c) 2026 the hilcan developers. BSD-2-Clause.
 */
#ifndef HC_LSBUS_H
#define HC_LSBUS_H

#include <stddef.h>

/* A DBC signal bound to a plant variable (value reference of a Real) or, for the
 * status message's "applied" signals, to the index of a command binding. */
typedef struct {
    const char *signal;
    unsigned int index;
} hc_ls_binding;

/* One sensor message: its DBC name and the bound signals. */
typedef struct {
    const char *message;
    const hc_ls_binding *bindings;
    size_t count;
} hc_ls_sensor;

#endif
