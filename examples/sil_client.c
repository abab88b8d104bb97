/* A SIL controller client in C (libc only): runs an exported controller against `harness sil`.
 *   cc -O2 -o sil_client examples/sil_client.c
 *   harness sil RUN --case MOMS:24:collocated --controller-cmd "./sil_client ctrl.json"
 * Usage: sil_client CONTROLLER.json [unix:PATH | tcp:HOST:PORT]  (default: $MOMS_SIL_ADDRESS).
 * Frames: u32 little-endian body length, u8 type, protobuf body (README). Replace step() with yours. It polls
 * for up to $MOMS_SIL_SPIN_US (default 2000) us before a blocking read: no wake-up per tick, a busy core. */
#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <sched.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>

enum { HELLO = 1, WELCOME, SENSOR, ACTUATOR, GOODBYE, MAXN = 512, VERSION = 1 };
static int fd, nx, nz, nu; static long long spin_ns = 2000000;
static double *A, *B, *C, *D, x[MAXN], xn[MAXN], z[MAXN], u[MAXN];
static void die(const char *m) { fprintf(stderr, "sil_client: %s\n", m); exit(1); }
static char *slurp(const char *path) {
    FILE *f = fopen(path, "rb"); long n; char *s;
    if (!f) die("cannot open the controller file");
    fseek(f, 0, SEEK_END); n = ftell(f); rewind(f);
    s = malloc(n + 1); if (fread(s, 1, n, f) != (size_t)n) die("cannot read the controller file");
    s[n] = 0; fclose(f); return s;
}
/* the numbers of JSON key "key" (a number or nested arrays of numbers), row-major */
static double *numbers(const char *doc, const char *key, int n) {
    char pat[32]; const char *p; char *end; double *out = malloc(sizeof(double) * (n ? n : 1)); int i = 0;
    snprintf(pat, sizeof pat, "\"%s\":", key);
    if (!(p = strstr(doc, pat))) die("a key is missing from the controller file");
    for (p += strlen(pat); i < n; p++) {
        if (*p == '-' || (*p >= '0' && *p <= '9')) { out[i++] = strtod(p, &end); p = end - 1; }
        else if (!strchr(" \n\r\t[],", *p)) die("unexpected character in a matrix");
    }
    return out;
}
static size_t put_varint(uint8_t *b, uint64_t v) {
    size_t i = 0; do { b[i] = v & 0x7f; v >>= 7; if (v) b[i] |= 0x80; i++; } while (v); return i; }
static uint64_t get_varint(const uint8_t **p) {
    uint64_t v = 0; int s = 0; while (**p & 0x80) { v |= (uint64_t)(*(*p)++ & 0x7f) << s; s += 7; }
    return v | (uint64_t)(*(*p)++) << s; }
/* frame = 5 header bytes + body already at f + 5: one write, so the server wakes once */
static void send_frame(int type, uint8_t *f, uint32_t n) {
    f[0] = n & 0xff; f[1] = n >> 8 & 0xff; f[2] = n >> 16 & 0xff; f[3] = n >> 24; f[4] = (uint8_t)type; n += 5;
    while (n) { ssize_t k = write(fd, f, n); if (k <= 0) die("write failed"); f += k; n -= k; }
}
static long long now_ns(void) { struct timespec t; clock_gettime(CLOCK_MONOTONIC, &t); return t.tv_sec * 1000000000LL + t.tv_nsec; }
static uint8_t in[2 << 20], *msg; static size_t beg, end;  /* bytes received: in[beg..end) */
static void fill(size_t need) {  /* until in[beg..] holds need bytes; one read() per message as a rule */
    struct pollfd p = {.fd = fd, .events = POLLIN}; long long until;
    if (beg == end) beg = end = 0;
    else if (beg + need > sizeof in) { memmove(in, in + beg, end - beg); end -= beg; beg = 0; }
    for (ssize_t k; end - beg < need; end += k) {
        for (until = now_ns() + spin_ns; poll(&p, 1, 0) == 0 && now_ns() < until;) sched_yield();
        if ((k = read(fd, in + end, sizeof in - end)) <= 0) die("the plant server closed the connection");
    }
}
/* reads one frame (body at msg); returns its type */
static int recv_frame(uint32_t *len) {
    fill(5); msg = in + beg;
    *len = msg[0] | msg[1] << 8 | msg[2] << 16 | (uint32_t)msg[3] << 24;
    if (*len > 1 << 20) die("frame too long");
    fill(5 + *len); msg = in + beg + 5; beg += 5 + *len;
    return msg[-1];
}
static uint64_t tick, ok, welcome[16]; static char reason[256];
/* decodes msg: varint fields 1 (tick), 3 (ok) and the Welcome's scalars, string field 1 (reason),
   and the packed doubles of field packed_field, appended to packed[*count...] */
static void fields(uint32_t len, double *packed, int packed_field, int *count) {
    const uint8_t *p = msg, *e = msg + len;
    while (p < e) {
        uint64_t key = get_varint(&p), f = key >> 3, w = key & 7, n;
        if (w == 0) { uint64_t v = get_varint(&p); if (f < 16) welcome[f] = v; if (f == 1) tick = v; if (f == 3) ok = v; }
        else if (w == 1) { if (f < 16) memcpy(&welcome[f], p, 8); p += 8; }
        else if (w == 2) {
            n = get_varint(&p);
            if ((int)f == packed_field) {  /* little-endian host */
                if (*count + n / 8 > MAXN || p + n > e) die("a packed field too long");
                memcpy(packed + *count, p, n); *count += n / 8; }
            else if (f == 1 && n < sizeof reason) { memcpy(reason, p, n); reason[n] = 0; }
            p += n;
        } else die("unexpected wire type");
    }
}
static void connect_to(const char *addr) {
    if (!strncmp(addr, "unix:", 5)) {
        struct sockaddr_un sa = {.sun_family = AF_UNIX};
        strncpy(sa.sun_path, addr + 5, sizeof sa.sun_path - 1); fd = socket(AF_UNIX, SOCK_STREAM, 0);
        if (connect(fd, (struct sockaddr *)&sa, sizeof sa)) die("cannot connect to the Unix socket");
    } else if (!strncmp(addr, "tcp:", 4)) {
        char host[256]; const char *c = strrchr(addr + 4, ':'); struct addrinfo *ai; int one = 1;
        if (!c || c - addr - 4 >= (long)sizeof host) die("address must be tcp:HOST:PORT");
        memcpy(host, addr + 4, c - addr - 4); host[c - addr - 4] = 0;
        if (getaddrinfo(host, c + 1, NULL, &ai)) die("cannot resolve the host");
        fd = socket(ai->ai_family, SOCK_STREAM, 0);
        if (connect(fd, ai->ai_addr, ai->ai_addrlen)) die("cannot connect over TCP");
        setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one); freeaddrinfo(ai);
    } else die("address must be unix:PATH or tcp:HOST:PORT");
}
/* out = M1 v1 + M2 v2 (M1 rows x n1, M2 rows x n2, row-major) */
static void affine(double *out, int rows, const double *m1, const double *v1, int n1, const double *m2,
                   const double *v2, int n2) {
    for (int i = 0; i < rows; i++) {
        double s = 0;
        for (int j = 0; j < n1; j++) s += m1[i * n1 + j] * v1[j];
        for (int j = 0; j < n2; j++) s += m2[i * n2 + j] * v2[j];
        out[i] = s;
    }
}
/* the controller: u = C x + D z, x <- A x + B z (replace with yours) */
static void step(void) {
    affine(u, nu, C, x, nx, D, z, nz); affine(xn, nx, A, x, nx, B, z, nz); memcpy(x, xn, sizeof(double) * nx);
}
int main(int argc, char **argv) {
    uint8_t frame[69 + 9 * MAXN], *out = frame + 5; size_t n; uint32_t len; int type, cnt = 0; const char *addr;
    long long t0; char *doc = argc > 1 ? slurp(argv[1]) : NULL;
    if (argc < 2) die("usage: sil_client CONTROLLER.json [ADDRESS]");
    addr = argc > 2 ? argv[2] : getenv("MOMS_SIL_ADDRESS");
    if (!addr) die("no address: give unix:PATH or tcp:HOST:PORT, or set MOMS_SIL_ADDRESS");
    if (getenv("MOMS_SIL_SPIN_US")) spin_ns = 1000 * atoll(getenv("MOMS_SIL_SPIN_US"));
    nx = (int)numbers(doc, "n_x", 1)[0]; nz = (int)numbers(doc, "n_z", 1)[0]; nu = (int)numbers(doc, "n_u", 1)[0];
    if (nx > MAXN || nz > MAXN || nu > MAXN) die("controller too large for MAXN");
    A = numbers(doc, "A", nx * nx); B = numbers(doc, "B", nx * nz); C = numbers(doc, "C", nu * nx); D = numbers(doc, "D", nu * nz);
    connect_to(addr);
    n = 0; out[n++] = 1 << 3; n += put_varint(out + n, VERSION);
    out[n++] = 2 << 3 | 2; out[n++] = 12; memcpy(out + n, "sil_client.c", 12); n += 12;
    send_frame(HELLO, frame, n);
    type = recv_frame(&len); fields(len, x, 10, &cnt);   /* Welcome: field 10 is the initial state */
    if (type == GOODBYE) { fprintf(stderr, "sil_client: refused: %s\n", reason); return 1; }
    if (type != WELCOME || (int)welcome[2] != nz || (int)welcome[3] != nu || (cnt && cnt != nx))
        die("the plant's dimensions differ from the controller file's (export the same case)");
    for (;;) {
        tick = 0; cnt = 0; type = recv_frame(&len); t0 = now_ns();
        if (type == GOODBYE) { ok = 0; fields(len, z, -1, &cnt); fprintf(stderr, "sil_client: goodbye: %s\n", reason); return ok ? 0 : 1; }
        fields(len, z, 3, &cnt);
        if (type != SENSOR || cnt != nz) die("unexpected message from the plant server");
        step();
        n = 0; out[n++] = 1 << 3; n += put_varint(out + n, tick);
        out[n++] = 2 << 3 | 2; n += put_varint(out + n, 8 * (uint64_t)nu); memcpy(out + n, u, 8 * nu); n += 8 * nu;
        out[n++] = 3 << 3; n += put_varint(out + n, (uint64_t)(now_ns() - t0));
        send_frame(ACTUATOR, frame, n);
    }
}
