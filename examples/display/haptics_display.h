/*
 * haptics_display.h — the haptics runtime's display frame (layout version 1) for C devices.
 *
 * Layout, version rule, CRC and the device-side watchdog rule: docs/display-protocol.md.
 * The Rust encoder is runtime/src/display/wire.rs; runtime/tests/display_examples.rs compiles
 * this header and decodes frames the encoder wrote, so the two agree.
 *
 * Header-only, C99 (C11 for the static asserts), no allocation, no libc beyond memcpy. The frame
 * is little-endian: hxfc_decode() reads it byte by byte, so it also works on big-endian CPUs and
 * never performs an unaligned load.
 *
 * Device-side rule: zero the actuators if no NEW seq (greater than the last one acted on) arrived
 * for N ms (3 ms in the runtime), or if faults has HXFC_FAULT_WATCHDOG_ZEROED or
 * HXFC_FAULT_SHUTTING_DOWN set (hxfc_demands_zero()).
 */
#ifndef HAPTICS_DISPLAY_H
#define HAPTICS_DISPLAY_H

#include <stddef.h>
#include <stdint.h>
#include <string.h>

#define HXFC_VERSION 1u
#define HXFC_FRAME_BYTES 204u
#define HXFC_MAX_CHANNELS 16u

/* flags */
#define HXFC_FLAG_FREQUENCY_VALID (1u << 0)

/* faults: low 16 bits from force synthesis, high 16 from the display output */
#define HXFC_FAULT_VISION_STALE (1u << 0)
#define HXFC_FAULT_KINEMATICS_STALE (1u << 1)
#define HXFC_FAULT_NON_FINITE_INPUT (1u << 2)
#define HXFC_FAULT_NO_VISION_YET (1u << 3)
#define HXFC_FAULT_NO_KINEMATICS_YET (1u << 4)
#define HXFC_FAULT_CLAMPED (1u << 5)
#define HXFC_FAULT_RATE_LIMITED (1u << 6)
#define HXFC_FAULT_SHUTTING_DOWN (1u << 7)
#define HXFC_FAULT_KINEMATICS_DEAD (1u << 8)
#define HXFC_FAULT_CAMERA_DEAD (1u << 9)
#define HXFC_FAULT_VISION_DEAD (1u << 10)
#define HXFC_FAULT_KINEMATICS_BRIDGED (1u << 11) /* information: last robot sample held, no fade */
#define HXFC_FAULT_STIFFNESS_FALLBACK (1u << 12) /* information: live stiffness fit fell back, no fade */
#define HXFC_FAULT_CONTACT_HELD (1u << 13) /* information: contact held by the robot's effort over invalid frames, no fade */
#define HXFC_FAULT_EFFORT_MISSING (1u << 14) /* the method needs the robot's joint effort and the robot state has none; fading to zero */
#define HXFC_FAULT_WATCHDOG_ZEROED (1u << 16)
#define HXFC_FAULT_SATURATED (1u << 17)
#define HXFC_FAULT_NON_FINITE_FORCE (1u << 18)

/* contact */
#define HXFC_CONTACT_FREE 0u
#define HXFC_CONTACT_IN_CONTACT 1u
#define HXFC_CONTACT_RELEASING 2u

/* The wire image, field for field (little-endian on the wire). Every field is naturally aligned,
 * so packing changes nothing on common ABIs; it only guards against exotic padding. */
#if defined(__GNUC__) || defined(__clang__)
#define HXFC_PACKED __attribute__((packed))
#else
#define HXFC_PACKED
#endif

typedef struct HXFC_PACKED hxfc_frame {
    uint8_t magic[4];        /* "HXFC" */
    uint16_t version;        /* 1 */
    uint16_t frame_bytes;    /* 204 */
    uint64_t seq;            /* ForceCommand tick_seq */
    uint64_t deadline_ns;    /* host CLOCK_MONOTONIC */
    uint64_t published_ns;
    uint64_t sent_ns;
    float force_n[3];        /* base axes, newtons */
    float force_norm_n;
    uint32_t contact;        /* HXFC_CONTACT_* */
    uint32_t faults;         /* HXFC_FAULT_* */
    uint32_t method;
    uint16_t channel_count;  /* 0..=16 */
    uint16_t flags;          /* HXFC_FLAG_* */
    float amplitude[HXFC_MAX_CHANNELS];    /* [0, 1] */
    float frequency_hz[HXFC_MAX_CHANNELS]; /* Hz, 0 unless HXFC_FLAG_FREQUENCY_VALID */
    uint32_t crc32;          /* CRC-32/IEEE of bytes 0..200 */
} hxfc_frame;

#if defined(__STDC_VERSION__) && __STDC_VERSION__ >= 201112L
_Static_assert(sizeof(float) == 4, "float must be IEEE-754 binary32");
_Static_assert(sizeof(hxfc_frame) == HXFC_FRAME_BYTES, "hxfc_frame size");
_Static_assert(offsetof(hxfc_frame, magic) == 0, "magic");
_Static_assert(offsetof(hxfc_frame, version) == 4, "version");
_Static_assert(offsetof(hxfc_frame, frame_bytes) == 6, "frame_bytes");
_Static_assert(offsetof(hxfc_frame, seq) == 8, "seq");
_Static_assert(offsetof(hxfc_frame, deadline_ns) == 16, "deadline_ns");
_Static_assert(offsetof(hxfc_frame, published_ns) == 24, "published_ns");
_Static_assert(offsetof(hxfc_frame, sent_ns) == 32, "sent_ns");
_Static_assert(offsetof(hxfc_frame, force_n) == 40, "force_n");
_Static_assert(offsetof(hxfc_frame, force_norm_n) == 52, "force_norm_n");
_Static_assert(offsetof(hxfc_frame, contact) == 56, "contact");
_Static_assert(offsetof(hxfc_frame, faults) == 60, "faults");
_Static_assert(offsetof(hxfc_frame, method) == 64, "method");
_Static_assert(offsetof(hxfc_frame, channel_count) == 68, "channel_count");
_Static_assert(offsetof(hxfc_frame, flags) == 70, "flags");
_Static_assert(offsetof(hxfc_frame, amplitude) == 72, "amplitude");
_Static_assert(offsetof(hxfc_frame, frequency_hz) == 136, "frequency_hz");
_Static_assert(offsetof(hxfc_frame, crc32) == 200, "crc32");
#endif

typedef enum hxfc_status {
    HXFC_OK = 0,
    HXFC_ERR_SHORT,         /* fewer bytes than a frame */
    HXFC_ERR_LONG,          /* more bytes than a frame */
    HXFC_ERR_MAGIC,         /* field magic */
    HXFC_ERR_VERSION,       /* field version: not 1 */
    HXFC_ERR_FRAME_BYTES,   /* field frame_bytes: not 204 */
    HXFC_ERR_CRC,           /* field crc32 */
    HXFC_ERR_CHANNEL_COUNT, /* field channel_count > 16 */
    HXFC_ERR_CONTACT,       /* field contact: unknown code */
    HXFC_ERR_NON_FINITE,    /* force_n / force_norm_n */
    HXFC_ERR_CHANNEL_RANGE  /* amplitude outside [0, 1] or frequency_hz < 0 / not finite */
} hxfc_status;

static inline const char *hxfc_status_name(hxfc_status s) {
    switch (s) {
    case HXFC_OK: return "ok";
    case HXFC_ERR_SHORT: return "short";
    case HXFC_ERR_LONG: return "long";
    case HXFC_ERR_MAGIC: return "magic";
    case HXFC_ERR_VERSION: return "version";
    case HXFC_ERR_FRAME_BYTES: return "frame_bytes";
    case HXFC_ERR_CRC: return "crc32";
    case HXFC_ERR_CHANNEL_COUNT: return "channel_count";
    case HXFC_ERR_CONTACT: return "contact";
    case HXFC_ERR_NON_FINITE: return "non_finite";
    case HXFC_ERR_CHANNEL_RANGE: return "channel_range";
    }
    return "unknown";
}

/* CRC-32/IEEE (reflected 0xEDB88320, init and final XOR 0xFFFFFFFF), bitwise: no table, so it
 * fits the smallest device. hxfc_crc32("123456789", 9) == 0xCBF43926. */
static inline uint32_t hxfc_crc32(const uint8_t *data, size_t len) {
    uint32_t crc = 0xFFFFFFFFu;
    for (size_t i = 0; i < len; i++) {
        crc ^= data[i];
        for (int b = 0; b < 8; b++) {
            crc = (crc >> 1) ^ (0xEDB88320u & (0u - (crc & 1u)));
        }
    }
    return crc ^ 0xFFFFFFFFu;
}

static inline uint16_t hxfc_u16(const uint8_t *p) { return (uint16_t)(p[0] | (p[1] << 8)); }
static inline uint32_t hxfc_u32(const uint8_t *p) {
    return (uint32_t)p[0] | ((uint32_t)p[1] << 8) | ((uint32_t)p[2] << 16) | ((uint32_t)p[3] << 24);
}
static inline uint64_t hxfc_u64(const uint8_t *p) { return (uint64_t)hxfc_u32(p) | ((uint64_t)hxfc_u32(p + 4) << 32); }
static inline float hxfc_f32(const uint8_t *p) {
    uint32_t u = hxfc_u32(p);
    float f;
    memcpy(&f, &u, sizeof f);
    return f;
}
/* Finite without <math.h>: an IEEE-754 binary32 with an all-ones exponent is inf or NaN. */
static inline int hxfc_finite(float f) {
    uint32_t u;
    memcpy(&u, &f, sizeof u);
    return (u & 0x7F800000u) != 0x7F800000u;
}

/* Decodes `len` bytes into `out` with the same checks, in the same order, as the Rust decoder.
 * On error `out` is unspecified: keep acting on the previous frame's watchdog, or zero. */
static inline hxfc_status hxfc_decode(const uint8_t *buf, size_t len, hxfc_frame *out) {
    if (len < 8) return HXFC_ERR_SHORT;
    if (memcmp(buf, "HXFC", 4) != 0) return HXFC_ERR_MAGIC;
    if (hxfc_u16(buf + 4) != HXFC_VERSION) return HXFC_ERR_VERSION;
    if (hxfc_u16(buf + 6) != HXFC_FRAME_BYTES) return HXFC_ERR_FRAME_BYTES;
    if (len < HXFC_FRAME_BYTES) return HXFC_ERR_SHORT;
    if (len > HXFC_FRAME_BYTES) return HXFC_ERR_LONG;
    if (hxfc_u32(buf + 200) != hxfc_crc32(buf, 200)) return HXFC_ERR_CRC;

    memcpy(out->magic, buf, 4);
    out->version = hxfc_u16(buf + 4);
    out->frame_bytes = hxfc_u16(buf + 6);
    out->seq = hxfc_u64(buf + 8);
    out->deadline_ns = hxfc_u64(buf + 16);
    out->published_ns = hxfc_u64(buf + 24);
    out->sent_ns = hxfc_u64(buf + 32);
    for (int i = 0; i < 3; i++) out->force_n[i] = hxfc_f32(buf + 40 + 4 * i);
    out->force_norm_n = hxfc_f32(buf + 52);
    out->contact = hxfc_u32(buf + 56);
    out->faults = hxfc_u32(buf + 60);
    out->method = hxfc_u32(buf + 64);
    out->channel_count = hxfc_u16(buf + 68);
    out->flags = hxfc_u16(buf + 70);
    out->crc32 = hxfc_u32(buf + 200);
    if (out->channel_count > HXFC_MAX_CHANNELS) return HXFC_ERR_CHANNEL_COUNT;
    if (out->contact > HXFC_CONTACT_RELEASING) return HXFC_ERR_CONTACT;
    for (int i = 0; i < 3; i++)
        if (!hxfc_finite(out->force_n[i])) return HXFC_ERR_NON_FINITE;
    if (!hxfc_finite(out->force_norm_n)) return HXFC_ERR_NON_FINITE;
    for (unsigned i = 0; i < HXFC_MAX_CHANNELS; i++) {
        /* Channels past channel_count are zero on the wire; they read as zero here too. */
        int used = i < out->channel_count;
        out->amplitude[i] = used ? hxfc_f32(buf + 72 + 4 * i) : 0.0f;
        out->frequency_hz[i] = used ? hxfc_f32(buf + 136 + 4 * i) : 0.0f;
        /* `!(a >= 0 && a <= 1)` also rejects NaN. */
        if (used && !(out->amplitude[i] >= 0.0f && out->amplitude[i] <= 1.0f)) return HXFC_ERR_CHANNEL_RANGE;
        if (used && !(hxfc_finite(out->frequency_hz[i]) && out->frequency_hz[i] >= 0.0f))
            return HXFC_ERR_CHANNEL_RANGE;
    }
    return HXFC_OK;
}

/* The frame's bits demand zero output (the watchdog's timeout is the other half of the rule). */
static inline int hxfc_demands_zero(const hxfc_frame *f) {
    return (f->faults & (HXFC_FAULT_WATCHDOG_ZEROED | HXFC_FAULT_SHUTTING_DOWN)) != 0;
}

/* The device-side watchdog: call hxfc_watchdog_arrival() for every decoded frame and
 * hxfc_watchdog_must_zero() every control cycle, with the device's own monotonic clock. */
typedef struct hxfc_watchdog {
    uint64_t timeout_ns;  /* e.g. 3000000 */
    uint64_t last_seq;
    uint64_t last_new_ns;
    int seen;             /* a frame has been accepted */
    int zero_bits;        /* the last accepted frame demands zero */
} hxfc_watchdog;

#define HXFC_RESTART_WINDOW 1024u

/* Returns 1 if the frame is new (act on it), 0 if it is a duplicate or late (ignore it). */
static inline int hxfc_watchdog_arrival(hxfc_watchdog *w, const hxfc_frame *f, uint64_t now_ns) {
    int is_new = !w->seen || f->seq > w->last_seq || (w->last_seq - f->seq > HXFC_RESTART_WINDOW);
    if (!is_new) return 0;
    w->seen = 1;
    w->last_seq = f->seq;
    w->last_new_ns = now_ns;
    w->zero_bits = hxfc_demands_zero(f);
    return 1;
}

static inline int hxfc_watchdog_must_zero(const hxfc_watchdog *w, uint64_t now_ns) {
    if (!w->seen || w->zero_bits) return 1;
    return now_ns > w->last_new_ns && now_ns - w->last_new_ns > w->timeout_ns;
}

/*
 * haptics_force_command: the runtime's own ForceCommand (runtime/src/contract.rs, #[repr(C)]),
 * for a C program on the same host that subscribes over iceoryx2 (its C bindings) instead of
 * UDP: service "haptics/force/command", payload type name "haptics::ForceCommand", file prefix
 * "hx_<instance>_". Native byte order, natural alignment (no packing); the static asserts and
 * runtime/tests/display_examples.rs keep it equal to the Rust layout.
 */
typedef struct haptics_force_command {
    uint64_t tick_seq;
    uint64_t deadline_ns;
    uint64_t published_ns;
    double force_n[3];              /* shaped command, N, robot base axes */
    double raw_force_n[3];          /* the method's estimate before shaping */
    double stiffness_n_per_m[4];    /* x, y, z+ (tension), z- (compression) */
    uint32_t contact;               /* HXFC_CONTACT_* */
    uint32_t method;
    uint64_t frame_capture_ns;      /* 0: no frame used */
    uint64_t frame_seq;
    uint64_t kinematics_sample_ns;  /* 0: no kinematics used */
    uint64_t kinematics_seq;
    uint32_t faults;                /* HXFC_FAULT_* bits 0..15 */
    uint32_t demo_id;               /* UINT32_MAX: none */
    uint32_t vision_contact;        /* HXFC_CONTACT_* from vision alone */
    uint32_t reserved;              /* 0 */
    double method_force_n[6][3];    /* every method's raw force (NaN: not computable) */
} haptics_force_command;

_Static_assert(sizeof(double) == 8, "double must be IEEE-754 binary64");
_Static_assert(sizeof(haptics_force_command) == 304, "haptics_force_command size");
_Static_assert(offsetof(haptics_force_command, force_n) == 24, "force_n");
_Static_assert(offsetof(haptics_force_command, contact) == 104, "contact");
_Static_assert(offsetof(haptics_force_command, frame_capture_ns) == 112, "frame_capture_ns");
_Static_assert(offsetof(haptics_force_command, faults) == 144, "faults");
_Static_assert(offsetof(haptics_force_command, method_force_n) == 160, "method_force_n");

#endif /* HAPTICS_DISPLAY_H */
