"""What both of pwmctl's FMUs share.

The controller's (:mod:`pwmctl.export.fmu`) and the plant's (:mod:`pwmctl.export.plant_fmu`) FMUs share the
``fmiModelDescription`` root with their capabilities (:func:`co_simulation_root`), the one-line form of a build
error (:func:`one_line`), and the C text of their wrappers: the platform and logging functions, the FMU state as a
copy of the instance's ``fmu_dynamic`` (serialized behind the GUID, checked by the wrapper's own ``invalid_state``
before it is taken), the derivative stubs and the status queries.

Each wrapper defines what these use, under the same names: ``fmu_instance`` (with ``d``, ``cb``, ``log_events``),
``fmu_dynamic``, ``instance()``, ``fail()``, ``invalid_state()``, ``MODE_ANY``, ``STATE_HEADER`` and ``FMU_GUID``.
:func:`with_shared_functions` puts them in at the template's markers.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Sequence

#: fmi2GetTypesPlatform, fmi2GetVersion, fmi2SetDebugLogging.
COMMON_FUNCTIONS = r'''
/* --- common functions ------------------------------------------------------------------------------------- */

const char *fmi2GetTypesPlatform(void)
{
    return fmi2TypesPlatform;
}

const char *fmi2GetVersion(void)
{
    return fmi2Version;
}

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories,
                               const fmi2String categories[])
{
    fmu_instance *m = instance(c, "fmi2SetDebugLogging", MODE_ANY);
    size_t i;
    int events = -1;
    if (m == NULL) {
        return fmi2Error;
    }
    if (nCategories > 0 && categories == NULL) {
        return fail(m, "fmi2SetDebugLogging: categories is NULL with nCategories = %lu", (unsigned long)nCategories);
    }
    for (i = 0; i < nCategories; i++) {
        if (categories[i] == NULL) {
            return fail(m, "fmi2SetDebugLogging: category %lu is NULL", (unsigned long)i);
        }
        if (strcmp(categories[i], "logEvents") == 0) {
            events = loggingOn ? 1 : 0;
        } else if (strcmp(categories[i], "logStatusError") != 0 && strcmp(categories[i], "logStatusDiscard") != 0) {
            return fail(m, "fmi2SetDebugLogging: unknown category \"%s\" (logEvents, logStatusDiscard, "
                        "logStatusError)", categories[i]);
        }
    }
    m->log_events = nCategories == 0 ? (loggingOn ? 1 : 0) : (events >= 0 ? events : m->log_events);
    return fmi2OK;
}
'''[1:]

#: fmi2Get/SetFMUstate, fmi2FreeFMUstate, the serialization, the directional and input/output derivatives (none).
STATE_FUNCTIONS = r'''
/* --- FMU state: a copy of fmu_dynamic ----------------------------------------------------------------------- */

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    fmu_instance *m = instance(c, "fmi2GetFMUstate", MODE_ANY);
    if (m == NULL) {
        return fmi2Error;
    }
    if (FMUstate == NULL) {
        return fail(m, "fmi2GetFMUstate: FMUstate is NULL");
    }
    if (*FMUstate == NULL) {
        *FMUstate = m->cb.allocateMemory(1, sizeof(fmu_dynamic));
        if (*FMUstate == NULL) {
            return fail(m, "fmi2GetFMUstate: out of memory");
        }
    }
    memcpy(*FMUstate, &m->d, sizeof(fmu_dynamic));
    return fmi2OK;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate)
{
    fmu_instance *m = instance(c, "fmi2SetFMUstate", MODE_ANY);
    const char *why;
    if (m == NULL) {
        return fmi2Error;
    }
    if (FMUstate == NULL) {
        return fail(m, "fmi2SetFMUstate: FMUstate is NULL");
    }
    why = invalid_state((const fmu_dynamic *)FMUstate);
    if (why != NULL) {
        return fail(m, "fmi2SetFMUstate: not a state of this FMU: %s; the instance is unchanged", why);
    }
    memcpy(&m->d, FMUstate, sizeof(fmu_dynamic));
    return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate *FMUstate)
{
    fmu_instance *m = instance(c, "fmi2FreeFMUstate", MODE_ANY);
    if (m == NULL) {
        return fmi2Error;
    }
    if (FMUstate == NULL) {
        return fail(m, "fmi2FreeFMUstate: FMUstate is NULL");
    }
    if (*FMUstate != NULL) {
        m->cb.freeMemory(*FMUstate);
        *FMUstate = NULL;
    }
    return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t *size)
{
    fmu_instance *m = instance(c, "fmi2SerializedFMUstateSize", MODE_ANY);
    if (m == NULL) {
        return fmi2Error;
    }
    if (FMUstate == NULL || size == NULL) {
        return fail(m, "fmi2SerializedFMUstateSize: FMUstate or size is NULL");
    }
    *size = STATE_HEADER + sizeof(fmu_dynamic);
    return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size)
{
    fmu_instance *m = instance(c, "fmi2SerializeFMUstate", MODE_ANY);
    if (m == NULL) {
        return fmi2Error;
    }
    if (FMUstate == NULL || serializedState == NULL) {
        return fail(m, "fmi2SerializeFMUstate: FMUstate or serializedState is NULL");
    }
    if (size != STATE_HEADER + sizeof(fmu_dynamic)) {
        return fail(m, "fmi2SerializeFMUstate: size = %lu, need %lu", (unsigned long)size,
                    (unsigned long)(STATE_HEADER + sizeof(fmu_dynamic)));
    }
    memcpy(serializedState, FMU_GUID, STATE_HEADER);
    memcpy(serializedState + STATE_HEADER, FMUstate, sizeof(fmu_dynamic));
    return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size,
                                   fmi2FMUstate *FMUstate)
{
    fmu_instance *m = instance(c, "fmi2DeSerializeFMUstate", MODE_ANY);
    fmu_dynamic probe;
    const char *why;
    if (m == NULL) {
        return fmi2Error;
    }
    if (serializedState == NULL || FMUstate == NULL) {
        return fail(m, "fmi2DeSerializeFMUstate: serializedState or FMUstate is NULL");
    }
    if (size != STATE_HEADER + sizeof(fmu_dynamic) || memcmp(serializedState, FMU_GUID, STATE_HEADER) != 0) {
        return fail(m, "fmi2DeSerializeFMUstate: not a state of this FMU (%lu bytes)", (unsigned long)size);
    }
    memcpy(&probe, serializedState + STATE_HEADER, sizeof(fmu_dynamic)); /* aligned, for the checks */
    why = invalid_state(&probe);
    if (why != NULL) {
        return fail(m, "fmi2DeSerializeFMUstate: not a state of this FMU: %s", why);
    }
    if (*FMUstate == NULL) {
        *FMUstate = m->cb.allocateMemory(1, sizeof(fmu_dynamic));
        if (*FMUstate == NULL) {
            return fail(m, "fmi2DeSerializeFMUstate: out of memory");
        }
    }
    memcpy(*FMUstate, &probe, sizeof(fmu_dynamic));
    return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown,
                                        const fmi2Real dvKnown[], fmi2Real dvUnknown[])
{
    fmu_instance *m = instance(c, "fmi2GetDirectionalDerivative", MODE_ANY);
    (void)vUnknown_ref;
    (void)nUnknown;
    (void)vKnown_ref;
    (void)nKnown;
    (void)dvKnown;
    (void)dvUnknown;
    return m == NULL ? fmi2Error : fail(m, "fmi2GetDirectionalDerivative: not provided "
                                        "(providesDirectionalDerivative = false)");
}

/* --- co-simulation ---------------------------------------------------------------------------------------- */

fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                       const fmi2Integer order[], const fmi2Real value[])
{
    fmu_instance *m = instance(c, "fmi2SetRealInputDerivatives", MODE_ANY);
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return m == NULL ? fmi2Error : fail(m, "fmi2SetRealInputDerivatives: the inputs are held over a step, "
                                        "not interpolated (canInterpolateInputs = false)");
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr,
                                        const fmi2Integer order[], fmi2Real value[])
{
    fmu_instance *m = instance(c, "fmi2GetRealOutputDerivatives", MODE_ANY);
    (void)vr;
    (void)nvr;
    (void)order;
    (void)value;
    return m == NULL ? fmi2Error : fail(m, "fmi2GetRealOutputDerivatives: not provided "
                                        "(maxOutputDerivativeOrder = 0)");
}
'''[1:]

#: fmi2CancelStep and the status queries.
STATUS_FUNCTIONS = r'''
fmi2Status fmi2CancelStep(fmi2Component c)
{
    fmu_instance *m = instance(c, "fmi2CancelStep", MODE_ANY);
    return m == NULL ? fmi2Error : fail(m, "fmi2CancelStep: fmi2DoStep never runs asynchronously "
                                        "(canRunAsynchronuously = false)");
}

static fmi2Status no_status(fmi2Component c, const char *function, fmi2StatusKind s)
{
    fmu_instance *m = instance(c, function, MODE_ANY);
    if (m == NULL) {
        return fmi2Error;
    }
    fmu_log(m, fmi2Discard, "logStatusDiscard", "%s: status kind %d is not available (fmi2DoStep never returns "
            "fmi2Pending; after an fmi2Discard, fmi2LastSuccessfulTime says where it stopped)", function, (int)s);
    return fmi2Discard;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status *value)
{
    (void)value;
    return no_status(c, "fmi2GetStatus", s);
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real *value)
{
    fmu_instance *m = instance(c, "fmi2GetRealStatus", MODE_ANY);
    if (m == NULL) {
        return fmi2Error;
    }
    if (s != fmi2LastSuccessfulTime) {
        return no_status(c, "fmi2GetRealStatus", s);
    }
    if (value == NULL) {
        return fail(m, "fmi2GetRealStatus: value is NULL");
    }
    *value = m->d.time;
    return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer *value)
{
    (void)value;
    return no_status(c, "fmi2GetIntegerStatus", s);
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean *value)
{
    fmu_instance *m = instance(c, "fmi2GetBooleanStatus", MODE_ANY);
    if (m == NULL) {
        return fmi2Error;
    }
    if (s != fmi2Terminated) {
        return no_status(c, "fmi2GetBooleanStatus", s);
    }
    if (value == NULL) {
        return fail(m, "fmi2GetBooleanStatus: value is NULL");
    }
    *value = fmi2False; /* the FMU never asks to end the simulation */
    return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String *value)
{
    (void)value;
    return no_status(c, "fmi2GetStringStatus", s);
}
'''[1:]


def with_shared_functions(template: str) -> str:
    """Return a wrapper template with the shared functions put in at its markers.

    The markers are ``@COMMON_FUNCTIONS@``, ``@STATE_FUNCTIONS@`` and ``@STATUS_FUNCTIONS@``, each on a line of its own.
    """
    return (template.replace("@COMMON_FUNCTIONS@\n", COMMON_FUNCTIONS)
            .replace("@STATE_FUNCTIONS@\n", STATE_FUNCTIONS)
            .replace("@STATUS_FUNCTIONS@\n", STATUS_FUNCTIONS))


def one_line(exc: BaseException) -> str:
    """Return an error's message on one line: a gcc failure's lines joined by `` | ``."""
    return " | ".join(line.strip() for line in str(exc).splitlines() if line.strip())


def co_simulation_root(model_name: str, guid: str, description: str, sources: Sequence[str]) -> ET.Element:
    """Return an FMU's ``fmiModelDescription`` element with its ``CoSimulation`` capabilities and source files.

    Both of pwmctl's FMUs (the controller's, the plant's) have the same capabilities: variable communication steps,
    no input interpolation, FMU state get/set and serialization, no directional derivatives.
    """
    root = ET.Element("fmiModelDescription", {
        "fmiVersion": "2.0", "modelName": model_name, "guid": guid, "description": description,
        "generationTool": "pwmctl", "variableNamingConvention": "flat"})
    cs = ET.SubElement(root, "CoSimulation", {
        "modelIdentifier": model_name, "needsExecutionTool": "false",
        "canHandleVariableCommunicationStepSize": "true", "canInterpolateInputs": "false",
        "maxOutputDerivativeOrder": "0", "canRunAsynchronuously": "false",
        "canBeInstantiatedOnlyOncePerProcess": "false", "canNotUseMemoryManagementFunctions": "false",
        "canGetAndSetFMUstate": "true", "canSerializeFMUstate": "true", "providesDirectionalDerivative": "false"})
    files = ET.SubElement(cs, "SourceFiles")
    for name in sources:
        ET.SubElement(files, "File", {"name": name})
    return root
