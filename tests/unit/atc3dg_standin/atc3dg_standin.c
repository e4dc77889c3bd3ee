/*
 * atc3dg_standin.c: a stand-in for NDI's ATC3DG library (3D Guidance trakSTAR / driveBAY), for
 * needlebench's tests.
 *
 * It exports the functions hardware/ndi/atc3dg.py binds, with the documented C signatures in
 * fixed-width types (USHORT uint16_t, SHORT int16_t, BOOL and every enum int32_t, the header's
 * ULONG as the host's unsigned long, or uint32_t with -DSTANDIN_ULONG32), and the documented
 * structures: SYSTEM_CONFIGURATION, SENSOR_CONFIGURATION / TRANSMITTER_CONFIGURATION and the
 * DOUBLE_POSITION_QUATERNION_TIME_Q record. It is written here from the API's description and
 * contains nothing of NDI's; the error code numbers and status bits are the API's, the texts
 * the stand-in's own.
 *
 * It simulates one system of n sensor ports (4, as a trakSTAR) and one transmitter. The tests
 * feed it the twin's truth: standin_stage_pose() sets where a sensor really is (mm, and its
 * orientation in the transmitter frame as a unit quaternion w, x, y, z), standin_commit()
 * ends a measurement cycle at a time stamp; GetAsynchronousRecord() then reports what the
 * device would: the position in inches unless METRIC was set, and the quaternion in the
 * device's own convention, rotating transmitter coordinates into sensor coordinates, which is
 * the conjugate of the sensor's orientation. It is strict where the real system may be
 * lenient (parameter sizes, record sizes, reading before a transmitter runs), so a driver that
 * gets them wrong fails. InitializeBIRDSystem resets the system's settings (80 Hz, inches, the
 * DOUBLE_POSITION_ANGLES format, no transmitter running) but not the world: the fed poses and
 * time stay. Thread-safe: the tests feed it while the driver's thread polls it.
 *
 * Build (the tests do this into pytest's tmp_path):
 *     gcc -shared -fPIC -O1 -pthread -o libATC3DGlib64.so atc3dg_standin.c
 * -DSTANDIN_ULONG32 builds ULONG as 32 bits (the Windows DLL's layout);
 * -DOMIT_<function> leaves that function out, as an older or foreign library would.
 *
 * Test hooks (not part of the library's API):
 *     standin_reset()                           power-up: 4 sensors attached, nothing pending
 *     standin_set_sensor_count(n)               sensor ports of the system (1..16)
 *     standin_stage_pose(port, x, y, z, qw, qx, qy, qz, quality)
 *                                               the sensor's true pose (mm, transmitter frame)
 *                                               and quality number for the next cycle
 *     standin_commit(time_s)                    a measurement cycle ends at time_s
 *     standin_set_attached(port, attached)      plug or unplug a sensor
 *     standin_set_transmitter_attached(a)       plug or unplug the transmitter
 *     standin_set_status(port, bits)            extra status bits (OUT_OF_MOTIONBOX, SATURATED)
 *     standin_fail_next(function, code, times)  the next `times` calls of `function` return
 *                                               `code` (the raw 32-bit error word)
 *     standin_corrupt_next(port, kind)          the first record read for `port` after the
 *                                               next commit carries garbage: 1 NaN x, 2 x of
 *                                               10 m, 3 a quaternion of norm 3, 4 a NaN time
 *                                               stamp (armed at the commit, so a re-read of
 *                                               the current cycle stays clean)
 *     standin_short_next(bytes)                 the next read writes only `bytes` bytes
 *     standin_disconnect(), standin_reconnect() the USB link goes (every call fails with
 *                                               LOST_CONNECTION, the system forgets its
 *                                               initialisation) and comes back (uninitialised)
 *     standin_calls(function)                   calls of `function` since reset, -1 if unknown
 *     standin_initialized(), standin_measurement_rate(), standin_power_line_frequency(),
 *     standin_metric(), standin_transmitter_running() (-1: none), standin_data_format(port),
 *     standin_ulong_bytes()                     what the system holds
 */

#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#ifdef STANDIN_ULONG32
typedef uint32_t ULONG;
#else
typedef unsigned long ULONG;
#endif
typedef uint16_t USHORT;
typedef int16_t SHORT;
typedef int32_t BOOL;
typedef int32_t ENUM; /* every enum of the API is passed and stored as a C int */
typedef ULONG DEVICE_STATUS;

#define EXPORT __attribute__((visibility("default")))

/* the error word: flags in the top bits, the device's index in bits 16..19, the code below */
#define ERROR_FLAG 0x80000000u
#define WARNING_FLAG 0x40000000u
#define XMTR_ERROR_SOURCE 0x20000000u
#define RCVR_ERROR_SOURCE 0x10000000u

enum {
    E_SUCCESS = 0,
    E_ILLEGAL_COMMAND_PARAMETER = 6,
    E_PARAMETER_OUT_OF_RANGE = 7,
    E_COMMAND_TIME_OUT = 9,
    E_INCORRECT_PARAMETER_SIZE = 10,
    E_NO_DEVICES_FOUND = 14,
    E_INVALID_DEVICE_ID = 16,
    E_COMMAND_NOT_IMPLEMENTED = 24,
    E_NO_TRANSMITTER_RUNNING = 27,
    E_INCORRECT_RECORD_SIZE = 28,
    E_SENSOR_DISCONNECTED = 32,
    E_SYSTEM_UNINITIALIZED = 47,
    E_NO_TRANSMITTER_ATTACHED = 51,
    E_NO_SENSOR_ATTACHED = 52,
    E_LOST_CONNECTION = 65,
};

static const struct {
    int code;
    const char *text;
} ERROR_TEXTS[] = {
    {E_SUCCESS, "Stand-in: no error"},
    {E_ILLEGAL_COMMAND_PARAMETER, "Stand-in: illegal parameter type"},
    {E_PARAMETER_OUT_OF_RANGE, "Stand-in: parameter out of range"},
    {E_COMMAND_TIME_OUT, "Stand-in: command timed out"},
    {E_INCORRECT_PARAMETER_SIZE, "Stand-in: incorrect parameter size"},
    {E_NO_DEVICES_FOUND, "Stand-in: no 3D Guidance system found"},
    {E_INVALID_DEVICE_ID, "Stand-in: device ID out of range"},
    {E_COMMAND_NOT_IMPLEMENTED, "Stand-in: command not implemented"},
    {E_NO_TRANSMITTER_RUNNING, "Stand-in: no transmitter running"},
    {E_INCORRECT_RECORD_SIZE, "Stand-in: record size does not match the data format"},
    {E_SENSOR_DISCONNECTED, "Stand-in: sensor disconnected"},
    {E_SYSTEM_UNINITIALIZED, "Stand-in: system not initialized"},
    {E_NO_TRANSMITTER_ATTACHED, "Stand-in: no transmitter attached"},
    {E_NO_SENSOR_ATTACHED, "Stand-in: no sensor attached"},
    {E_LOST_CONNECTION, "Stand-in: USB connection lost"},
};

/* DEVICE_STATUS bits */
#define GLOBAL_ERROR 0x00000001u
#define NOT_ATTACHED 0x00000002u
#define NON_EXISTENT 0x00000020u
#define UNINITIALIZED 0x00000040u
#define NO_TRANSMITTER_RUNNING 0x00000080u
#define INVALID_DEVICE 0x00000400u

/* parameter and format enumerations (values as the API numbers them) */
enum { SELECT_TRANSMITTER = 0, POWER_LINE_FREQUENCY = 1, MEASUREMENT_RATE = 3, METRIC = 5 };
enum { DATA_FORMAT = 0 };
enum { DOUBLE_POSITION_ANGLES = 12, DOUBLE_POSITION_QUATERNION_TIME_Q = 28 };
#define ALL_SENSORS 0xFFFF

typedef struct {
    double measurementRate;
    double powerLineFrequency;
    double maximumRange;
    ENUM agcMode;
    int32_t numberBoards;
    int32_t numberSensors;
    int32_t numberTransmitters;
    int32_t transmitterIDRunning;
    BOOL metric;
} SYSTEM_CONFIGURATION;

typedef struct {
    ULONG serialNumber;
    USHORT boardNumber;
    USHORT channelNumber;
    ENUM type;
    BOOL attached;
} SENSOR_CONFIGURATION;

typedef struct {
    ULONG serialNumber;
    USHORT boardNumber;
    USHORT channelNumber;
    ENUM type;
    BOOL attached;
} TRANSMITTER_CONFIGURATION;

typedef struct {
    double x, y, z;
    double q[4];
    double time;
    USHORT quality;
} DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD;

typedef struct {
    double x, y, z;
    double a, e, r;
} DOUBLE_POSITION_ANGLES_RECORD;

enum { MAX_SENSORS = 16, MAX_INJECTIONS = 8, PORTS_PER_BOARD = 4 };
enum { TYPE_800_BB_SENSOR = 11, TYPE_800_BB_STD_TRANSMITTER = 12 };
static const double INCH_MM = 25.4;
static const double DEFAULT_RATE_HZ = 80.0;

typedef struct {
    int attached;
    unsigned extra_status;
    int format;
    double staged[7], pose[7]; /* x, y, z mm; w, x, y, z */
    USHORT staged_quality, quality;
    int corrupt, corrupt_staged; /* staged: armed for the next committed cycle */
} Sensor;

typedef struct {
    char function[64];
    int32_t code;
    int times;
} Injection;

static pthread_mutex_t lock = PTHREAD_MUTEX_INITIALIZER;
static Sensor sensors[MAX_SENSORS];
static int n_sensors = 4;
static int transmitter_attached = 1;
static int linked = 1, initialized;
static double rate_hz = DEFAULT_RATE_HZ, power_line_hz = 60.0, cycle_time_s;
static BOOL metric;
static int transmitter_running = -1;
static int short_bytes = -1;
static Injection injections[MAX_INJECTIONS];

static const char *const FUNCTIONS[] = {
    "InitializeBIRDSystem", "GetBIRDSystemConfiguration", "GetTransmitterConfiguration",
    "GetSensorConfiguration", "SetSystemParameter", "GetSensorParameter", "SetSensorParameter",
    "GetAsynchronousRecord", "GetSensorStatus", "GetErrorText", "CloseBIRDSystem",
};
enum { N_FUNCTIONS = sizeof(FUNCTIONS) / sizeof(FUNCTIONS[0]) };
static unsigned calls[N_FUNCTIONS];

static int function_index(const char *name) {
    for (int i = 0; i < N_FUNCTIONS; i++)
        if (strcmp(FUNCTIONS[i], name) == 0) return i;
    return -1;
}

static int32_t word(unsigned flags, int code) { return (int32_t)(flags | (unsigned)code); }
static int32_t error(int code) { return word(ERROR_FLAG, code); }
static int32_t sensor_error(int code, int id) {
    return word(ERROR_FLAG | RCVR_ERROR_SOURCE | ((unsigned)(id & 0xF) << 16), code);
}

/* Count the call and take a pending injection; 0 when the call may go on. */
static int32_t injected(const char *name) {
    int i = function_index(name);
    if (i >= 0) calls[i]++;
    for (int k = 0; k < MAX_INJECTIONS; k++) {
        Injection *inj = &injections[k];
        if (inj->times > 0 && strcmp(inj->function, name) == 0) {
            inj->times--;
            return inj->code;
        }
    }
    return 0;
}

/* Count, take an injection, and refuse when the link is down or the system uninitialised. */
static int32_t enter(const char *name) {
    int32_t code = injected(name);
    if (code) return code;
    if (!linked) return error(E_LOST_CONNECTION);
    if (!initialized) return error(E_SYSTEM_UNINITIALIZED);
    return 0;
}

static size_t format_size(int format) {
    if (format == DOUBLE_POSITION_QUATERNION_TIME_Q)
        return sizeof(DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD);
    return sizeof(DOUBLE_POSITION_ANGLES_RECORD);
}

static void power_up_settings(void) {
    rate_hz = DEFAULT_RATE_HZ;
    metric = 0;
    transmitter_running = -1;
    for (int i = 0; i < MAX_SENSORS; i++) sensors[i].format = DOUBLE_POSITION_ANGLES;
}

/* ---- the API ------------------------------------------------------------------------------ */

#ifndef OMIT_InitializeBIRDSystem
EXPORT int InitializeBIRDSystem(void) {
    pthread_mutex_lock(&lock);
    int32_t code = injected("InitializeBIRDSystem");
    if (!code && !linked) code = error(E_NO_DEVICES_FOUND);
    if (!code && !transmitter_attached)
        code = word(WARNING_FLAG | XMTR_ERROR_SOURCE, E_NO_TRANSMITTER_ATTACHED);
    if (!code || (code & WARNING_FLAG && !(code & ERROR_FLAG))) {
        power_up_settings();
        initialized = 1;
    }
    pthread_mutex_unlock(&lock);
    return code;
}
#endif

#ifndef OMIT_GetBIRDSystemConfiguration
EXPORT int GetBIRDSystemConfiguration(SYSTEM_CONFIGURATION *config) {
    pthread_mutex_lock(&lock);
    int32_t code = enter("GetBIRDSystemConfiguration");
    if (!code && config == NULL) code = error(E_ILLEGAL_COMMAND_PARAMETER);
    if (!code) {
        config->measurementRate = rate_hz;
        config->powerLineFrequency = power_line_hz;
        config->maximumRange = 36.0;
        config->agcMode = 0;
        config->numberBoards = (n_sensors + PORTS_PER_BOARD - 1) / PORTS_PER_BOARD;
        config->numberSensors = n_sensors;
        config->numberTransmitters = 1;
        config->transmitterIDRunning = transmitter_running;
        config->metric = metric;
    }
    pthread_mutex_unlock(&lock);
    return code;
}
#endif

#ifndef OMIT_GetTransmitterConfiguration
EXPORT int GetTransmitterConfiguration(USHORT id, TRANSMITTER_CONFIGURATION *config) {
    pthread_mutex_lock(&lock);
    int32_t code = enter("GetTransmitterConfiguration");
    if (!code && (config == NULL || id >= 1)) code = error(E_INVALID_DEVICE_ID);
    if (!code) {
        config->serialNumber = (ULONG)(0xA5000 + id);
        config->boardNumber = 0;
        config->channelNumber = 0;
        config->type = TYPE_800_BB_STD_TRANSMITTER;
        config->attached = transmitter_attached;
    }
    pthread_mutex_unlock(&lock);
    return code;
}
#endif

#ifndef OMIT_GetSensorConfiguration
EXPORT int GetSensorConfiguration(USHORT id, SENSOR_CONFIGURATION *config) {
    pthread_mutex_lock(&lock);
    int32_t code = enter("GetSensorConfiguration");
    if (!code && (config == NULL || id >= n_sensors)) code = error(E_INVALID_DEVICE_ID);
    if (!code) {
        config->serialNumber = (ULONG)(55000 + id);
        config->boardNumber = (USHORT)(id / PORTS_PER_BOARD);
        config->channelNumber = (USHORT)(id % PORTS_PER_BOARD);
        config->type = TYPE_800_BB_SENSOR;
        config->attached = sensors[id].attached;
    }
    pthread_mutex_unlock(&lock);
    return code;
}
#endif

#ifndef OMIT_SetSystemParameter
EXPORT int SetSystemParameter(ENUM type, void *buffer, int size) {
    pthread_mutex_lock(&lock);
    int32_t code = enter("SetSystemParameter");
    if (!code && buffer == NULL) code = error(E_ILLEGAL_COMMAND_PARAMETER);
    if (!code) {
        switch (type) {
        case SELECT_TRANSMITTER: {
            if (size != (int)sizeof(SHORT)) {
                code = error(E_INCORRECT_PARAMETER_SIZE);
                break;
            }
            SHORT id = *(SHORT *)buffer;
            if (id == -1)
                transmitter_running = -1;
            else if (id < 0 || id >= 1)
                code = error(E_INVALID_DEVICE_ID);
            else if (!transmitter_attached)
                code = word(ERROR_FLAG | XMTR_ERROR_SOURCE, E_NO_TRANSMITTER_ATTACHED);
            else
                transmitter_running = id;
            break;
        }
        case POWER_LINE_FREQUENCY: {
            if (size != (int)sizeof(double)) {
                code = error(E_INCORRECT_PARAMETER_SIZE);
                break;
            }
            double hz = *(double *)buffer;
            if (hz != 50.0 && hz != 60.0)
                code = error(E_PARAMETER_OUT_OF_RANGE);
            else
                power_line_hz = hz;
            break;
        }
        case MEASUREMENT_RATE: {
            if (size != (int)sizeof(double)) {
                code = error(E_INCORRECT_PARAMETER_SIZE);
                break;
            }
            double hz = *(double *)buffer;
            if (!(hz >= 20.0 && hz <= 255.0))
                code = error(E_PARAMETER_OUT_OF_RANGE);
            else
                rate_hz = hz;
            break;
        }
        case METRIC:
            if (size != (int)sizeof(BOOL))
                code = error(E_INCORRECT_PARAMETER_SIZE);
            else
                metric = *(BOOL *)buffer ? 1 : 0;
            break;
        default:
            code = error(E_ILLEGAL_COMMAND_PARAMETER);
        }
    }
    pthread_mutex_unlock(&lock);
    return code;
}
#endif

#ifndef OMIT_GetSensorParameter
EXPORT int GetSensorParameter(USHORT id, ENUM type, void *buffer, int size) {
    pthread_mutex_lock(&lock);
    int32_t code = enter("GetSensorParameter");
    if (!code && id >= n_sensors) code = sensor_error(E_INVALID_DEVICE_ID, id);
    if (!code && (buffer == NULL || type != DATA_FORMAT)) code = error(E_ILLEGAL_COMMAND_PARAMETER);
    if (!code && size != (int)sizeof(ENUM)) code = error(E_INCORRECT_PARAMETER_SIZE);
    if (!code) *(ENUM *)buffer = sensors[id].format;
    pthread_mutex_unlock(&lock);
    return code;
}
#endif

#ifndef OMIT_SetSensorParameter
EXPORT int SetSensorParameter(USHORT id, ENUM type, void *buffer, int size) {
    pthread_mutex_lock(&lock);
    int32_t code = enter("SetSensorParameter");
    if (!code && id >= n_sensors) code = sensor_error(E_INVALID_DEVICE_ID, id);
    if (!code && (buffer == NULL || type != DATA_FORMAT)) code = error(E_ILLEGAL_COMMAND_PARAMETER);
    if (!code && size != (int)sizeof(ENUM)) code = error(E_INCORRECT_PARAMETER_SIZE);
    if (!code) {
        ENUM format = *(ENUM *)buffer;
        if (format != DOUBLE_POSITION_ANGLES && format != DOUBLE_POSITION_QUATERNION_TIME_Q)
            code = error(E_COMMAND_NOT_IMPLEMENTED);
        else
            sensors[id].format = format;
    }
    pthread_mutex_unlock(&lock);
    return code;
}
#endif

/* What the device reports for one sensor, in its own units and quaternion convention. */
static void encode(int id, unsigned char *out) {
    Sensor *s = &sensors[id];
    double scale = metric ? 1.0 : 1.0 / INCH_MM;
    if (s->format == DOUBLE_POSITION_QUATERNION_TIME_Q) {
        DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD r;
        memset(&r, 0, sizeof(r));
        if (s->attached) {
            r.x = s->pose[0] * scale;
            r.y = s->pose[1] * scale;
            r.z = s->pose[2] * scale;
            /* transmitter coordinates into sensor coordinates: the conjugate */
            r.q[0] = s->pose[3];
            r.q[1] = -s->pose[4];
            r.q[2] = -s->pose[5];
            r.q[3] = -s->pose[6];
            r.quality = s->quality;
        }
        r.time = cycle_time_s; /* the board runs its cycle whether or not a sensor is there */
        switch (s->corrupt) {
        case 1: r.x = NAN; break;
        case 2: r.x = 10000.0 * scale; break;
        case 3: for (int k = 0; k < 4; k++) r.q[k] *= 3.0; break;
        case 4: r.time = NAN; break;
        default: break;
        }
        memcpy(out, &r, sizeof(r));
    } else {
        DOUBLE_POSITION_ANGLES_RECORD r;
        memset(&r, 0, sizeof(r));
        if (s->attached) {
            r.x = s->pose[0] * scale;
            r.y = s->pose[1] * scale;
            r.z = s->pose[2] * scale;
        }
        memcpy(out, &r, sizeof(r));
    }
    s->corrupt = 0;
}

#ifndef OMIT_GetAsynchronousRecord
EXPORT int GetAsynchronousRecord(USHORT id, void *record, int size) {
    pthread_mutex_lock(&lock);
    int32_t code = enter("GetAsynchronousRecord");
    int first = 0, count = n_sensors;
    if (!code && id != ALL_SENSORS) {
        if (id >= n_sensors)
            code = sensor_error(E_INVALID_DEVICE_ID, id);
        else if (!sensors[id].attached)
            code = word(WARNING_FLAG | RCVR_ERROR_SOURCE | ((unsigned)id << 16),
                        E_NO_SENSOR_ATTACHED);
        first = id;
        count = 1;
    }
    if (!code && transmitter_running < 0) code = error(E_NO_TRANSMITTER_RUNNING);
    if (!code && record == NULL) code = error(E_ILLEGAL_COMMAND_PARAMETER);
    size_t expected = 0;
    for (int i = first; !code && i < first + count; i++) expected += format_size(sensors[i].format);
    if (!code && (size < 0 || (size_t)size != expected)) code = error(E_INCORRECT_RECORD_SIZE);
    if (!code) {
        unsigned char assembled[MAX_SENSORS * sizeof(DOUBLE_POSITION_QUATERNION_TIME_Q_RECORD)];
        size_t at = 0;
        for (int i = first; i < first + count; i++) {
            encode(i, assembled + at);
            at += format_size(sensors[i].format);
        }
        size_t n = expected;
        if (short_bytes >= 0 && (size_t)short_bytes < n) n = (size_t)short_bytes;
        short_bytes = -1;
        memcpy(record, assembled, n);
    }
    pthread_mutex_unlock(&lock);
    return code;
}
#endif

#ifndef OMIT_GetSensorStatus
EXPORT DEVICE_STATUS GetSensorStatus(USHORT id) {
    pthread_mutex_lock(&lock);
    int i = function_index("GetSensorStatus");
    calls[i]++;
    DEVICE_STATUS bits = 0;
    if (!linked)
        bits = GLOBAL_ERROR;
    else if (!initialized)
        bits = UNINITIALIZED;
    else if (id >= n_sensors)
        bits = NON_EXISTENT | INVALID_DEVICE;
    else {
        bits = sensors[id].extra_status;
        if (!sensors[id].attached) bits |= NOT_ATTACHED;
        if (transmitter_running < 0) bits |= NO_TRANSMITTER_RUNNING;
    }
    pthread_mutex_unlock(&lock);
    return bits;
}
#endif

#ifndef OMIT_GetErrorText
EXPORT int GetErrorText(int code, char *buffer, int size, ENUM type) {
    pthread_mutex_lock(&lock);
    calls[function_index("GetErrorText")]++;
    int number = (int)((uint32_t)code & 0xFFFFu);
    const char *text = "Stand-in: undocumented error";
    for (size_t k = 0; k < sizeof(ERROR_TEXTS) / sizeof(ERROR_TEXTS[0]); k++)
        if (ERROR_TEXTS[k].code == number) text = ERROR_TEXTS[k].text;
    if (buffer != NULL && size > 0) {
        if (type == 1) /* VERBOSE_MESSAGE */
            snprintf(buffer, (size_t)size, "%s (error word 0x%08X)", text, (uint32_t)code);
        else
            snprintf(buffer, (size_t)size, "%s", text);
    }
    pthread_mutex_unlock(&lock);
    return 0; /* no further message pending */
}
#endif

#ifndef OMIT_CloseBIRDSystem
EXPORT int CloseBIRDSystem(void) {
    pthread_mutex_lock(&lock);
    int32_t code = injected("CloseBIRDSystem");
    if (!code && !linked) code = error(E_LOST_CONNECTION);
    initialized = 0;
    transmitter_running = -1;
    pthread_mutex_unlock(&lock);
    return code;
}
#endif

/* ---- test hooks ----------------------------------------------------------------------------- */

EXPORT void standin_reset(void) {
    pthread_mutex_lock(&lock);
    memset(sensors, 0, sizeof(sensors));
    for (int i = 0; i < MAX_SENSORS; i++) {
        Sensor *s = &sensors[i];
        s->attached = 1;
        s->staged[3] = s->pose[3] = 1.0; /* identity at the transmitter's origin */
    }
    n_sensors = 4;
    transmitter_attached = 1;
    linked = 1;
    initialized = 0;
    power_line_hz = 60.0;
    cycle_time_s = 0.0;
    short_bytes = -1;
    power_up_settings();
    memset(injections, 0, sizeof(injections));
    memset(calls, 0, sizeof(calls));
    pthread_mutex_unlock(&lock);
}

/* a process that loads the library without the hooks sees a powered-up system */
__attribute__((constructor)) static void power_up(void) { standin_reset(); }

EXPORT void standin_set_sensor_count(int n) {
    pthread_mutex_lock(&lock);
    if (n >= 1 && n <= MAX_SENSORS) n_sensors = n;
    pthread_mutex_unlock(&lock);
}

EXPORT void standin_stage_pose(int port, double x, double y, double z, double qw, double qx,
                               double qy, double qz, int quality) {
    if (port < 0 || port >= MAX_SENSORS) return;
    pthread_mutex_lock(&lock);
    double v[7] = {x, y, z, qw, qx, qy, qz};
    memcpy(sensors[port].staged, v, sizeof(v));
    sensors[port].staged_quality = (USHORT)quality;
    pthread_mutex_unlock(&lock);
}

EXPORT void standin_commit(double time_s) {
    pthread_mutex_lock(&lock);
    for (int i = 0; i < MAX_SENSORS; i++) {
        memcpy(sensors[i].pose, sensors[i].staged, sizeof(sensors[i].pose));
        sensors[i].quality = sensors[i].staged_quality;
        if (sensors[i].corrupt_staged) {
            sensors[i].corrupt = sensors[i].corrupt_staged;
            sensors[i].corrupt_staged = 0;
        }
    }
    cycle_time_s = time_s;
    pthread_mutex_unlock(&lock);
}

EXPORT void standin_set_attached(int port, int attached) {
    if (port < 0 || port >= MAX_SENSORS) return;
    pthread_mutex_lock(&lock);
    sensors[port].attached = attached ? 1 : 0;
    pthread_mutex_unlock(&lock);
}

EXPORT void standin_set_transmitter_attached(int attached) {
    pthread_mutex_lock(&lock);
    transmitter_attached = attached ? 1 : 0;
    if (!attached) transmitter_running = -1;
    pthread_mutex_unlock(&lock);
}

EXPORT void standin_set_status(int port, unsigned bits) {
    if (port < 0 || port >= MAX_SENSORS) return;
    pthread_mutex_lock(&lock);
    sensors[port].extra_status = bits;
    pthread_mutex_unlock(&lock);
}

EXPORT void standin_fail_next(const char *function, int32_t code, int times) {
    if (function == NULL) return;
    pthread_mutex_lock(&lock);
    for (int k = 0; k < MAX_INJECTIONS; k++) {
        Injection *inj = &injections[k];
        if (inj->times <= 0) {
            snprintf(inj->function, sizeof(inj->function), "%s", function);
            inj->code = code;
            inj->times = times;
            break;
        }
    }
    pthread_mutex_unlock(&lock);
}

EXPORT void standin_corrupt_next(int port, int kind) {
    if (port < 0 || port >= MAX_SENSORS) return;
    pthread_mutex_lock(&lock);
    sensors[port].corrupt_staged = kind;
    pthread_mutex_unlock(&lock);
}

EXPORT void standin_short_next(int bytes) {
    pthread_mutex_lock(&lock);
    short_bytes = bytes;
    pthread_mutex_unlock(&lock);
}

EXPORT void standin_disconnect(void) {
    pthread_mutex_lock(&lock);
    linked = 0;
    initialized = 0;
    transmitter_running = -1;
    pthread_mutex_unlock(&lock);
}

EXPORT void standin_reconnect(void) {
    pthread_mutex_lock(&lock);
    linked = 1;
    pthread_mutex_unlock(&lock);
}

EXPORT int standin_calls(const char *function) {
    pthread_mutex_lock(&lock);
    int i = function ? function_index(function) : -1;
    int n = i < 0 ? -1 : (int)calls[i];
    pthread_mutex_unlock(&lock);
    return n;
}

EXPORT int standin_initialized(void) { return initialized; }
EXPORT double standin_measurement_rate(void) { return rate_hz; }
EXPORT double standin_power_line_frequency(void) { return power_line_hz; }
EXPORT int standin_metric(void) { return metric; }
EXPORT int standin_transmitter_running(void) { return transmitter_running; }
EXPORT int standin_ulong_bytes(void) { return (int)sizeof(ULONG); }
EXPORT int standin_data_format(int port) {
    return port >= 0 && port < MAX_SENSORS ? sensors[port].format : -1;
}
