/* port_posix.c - port.h as a native process: the link is stdio, a pty, TCP, a unix socket or two fds.
 *
 *   mflc_fw [--link stdio | pty | tcp:[HOST:]PORT | tcp-listen:[HOST:]PORT | unix:PATH | unix-listen:PATH
 *            | fd:IN,OUT] [--bus serial | slcan] [--can-node N] [--free-running | --lockstep]
 *
 * --bus slcan makes the link a CAN bus: the link carries SLCAN lines (firmware/core/proto/slcan.h), so with
 * --link pty python-can's `slcan` interface reaches the firmware as through a USB-CAN adaptor.
 * --bus socketcan:IFACE (Linux) makes the firmware a node on a SocketCAN interface (can0, vcan0); --link is
 * then unused. A raw CAN socket filtered to this node's identifiers; no end of file (the process runs until
 * it is stopped).
 *
 * The 100 Hz timer is CLOCK_MONOTONIC; port_idle() poll()s the link until the next tick is due. End of
 * file on the link (peer closed the pipe or socket) ends the process with status 0. Messages for tools
 * go to stderr, one line each: "PTY <path>", "TCP <port>" (tcp-listen, the port actually bound),
 * "UNIX <path>" (unix-listen).
 */
#define _GNU_SOURCE /* ppoll, accept4, posix_openpt, cfmakeraw */

#include "port.h"

#include "slcan_link.h"

#include <errno.h>
#include <fcntl.h>
#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <sys/un.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>
#ifdef __linux__
#include <linux/can.h>
#include <linux/can/raw.h>
#include <net/if.h>
#include <sys/ioctl.h>
#endif

#define TICK_NS 10000000LL /* 10 ms */
#define NS_PER_S 1000000000LL
/* A process stopped for longer than this (debugger, SIGSTOP) resynchronises instead of bursting. */
#define TICK_MAX_BACKLOG_NS NS_PER_S

void app_run(void);

static const char *link_spec = "stdio";
static uint8_t link_kind = PORT_LINK_SERIAL;
static uint8_t can_node = 1;
static const char *socketcan_iface; /* --bus socketcan:IFACE */
static int can_fd = -1;
static int link_in = -1;
static int link_out = -1;
static int pty_slave = -1; /* kept open so the master never sees EIO while no client is attached */
static int64_t t0_ns;
static int64_t next_tick_ns;

static void usage(FILE *f, const char *argv0)
{
    fprintf(f,
            "usage: %s [--link SPEC] [--free-running | --lockstep]\n"
            "  --link stdio                 the link is stdin/stdout (default)\n"
            "  --link pty                   new pseudo-terminal; prints 'PTY <path>' on stderr\n"
            "  --link tcp:[HOST:]PORT       connect to a TCP server (default host 127.0.0.1)\n"
            "  --link tcp-listen:[HOST:]PORT  accept one TCP client; prints 'TCP <port>' (0 = any port)\n"
            "  --link unix:PATH             connect to a unix stream socket\n"
            "  --link unix-listen:PATH      accept one client on a unix socket; prints 'UNIX <path>'\n"
            "  --link fd:IN,OUT             use inherited file descriptors\n"
            "  --bus serial                 the link carries COBS frames (default)\n"
            "  --bus slcan                  the link is a CAN bus in SLCAN lines (python-can interface slcan)\n"
            "  --bus socketcan:IFACE        a node on a SocketCAN interface (can0, vcan0; Linux); --link unused\n"
            "  --can-node N                 this firmware's CAN node, 1..7 (default 1)\n"
            "  --free-running / --lockstep  accepted for scripts; the host selects the mode over the link\n",
            argv0);
}

static void die(const char *what)
{
    fprintf(stderr, "mflc_fw: %s: %s\n", what, strerror(errno));
    exit(2);
}

static void die_msg(const char *what)
{
    fprintf(stderr, "mflc_fw: %s\n", what);
    exit(2);
}

static int64_t now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * NS_PER_S + ts.tv_nsec;
}

/* Split "[HOST:]PORT" into host (default 127.0.0.1) and port. */
static void split_host_port(const char *spec, char *host, size_t host_cap, char *port, size_t port_cap)
{
    const char *colon = strrchr(spec, ':');
    if (colon) {
        size_t n = (size_t)(colon - spec);
        if (n >= host_cap)
            die_msg("host name too long");
        memcpy(host, spec, n);
        host[n] = '\0';
        spec = colon + 1;
    } else {
        snprintf(host, host_cap, "127.0.0.1");
    }
    if (strlen(spec) >= port_cap || spec[0] == '\0')
        die_msg("bad TCP port");
    snprintf(port, port_cap, "%s", spec);
}

static void set_nodelay(int fd)
{
    int one = 1;
    (void)setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
}

static int open_tcp(const char *spec, int listen_mode)
{
    char host[256], port[16];
    split_host_port(spec, host, sizeof host, port, sizeof port);
    struct addrinfo hints = {0}, *res = NULL;
    hints.ai_family = AF_UNSPEC;
    hints.ai_socktype = SOCK_STREAM;
    hints.ai_flags = listen_mode ? AI_PASSIVE : 0;
    int rc = getaddrinfo(host, port, &hints, &res);
    if (rc != 0) {
        fprintf(stderr, "mflc_fw: %s: %s\n", spec, gai_strerror(rc));
        exit(2);
    }
    int fd = socket(res->ai_family, res->ai_socktype | SOCK_CLOEXEC, res->ai_protocol);
    if (fd < 0)
        die("socket");
    if (!listen_mode) {
        if (connect(fd, res->ai_addr, res->ai_addrlen) != 0)
            die("connect");
        freeaddrinfo(res);
        set_nodelay(fd);
        return fd;
    }
    int one = 1;
    (void)setsockopt(fd, SOL_SOCKET, SO_REUSEADDR, &one, sizeof one);
    if (bind(fd, res->ai_addr, res->ai_addrlen) != 0)
        die("bind");
    freeaddrinfo(res);
    if (listen(fd, 1) != 0)
        die("listen");
    struct sockaddr_storage sa;
    socklen_t len = sizeof sa;
    if (getsockname(fd, (struct sockaddr *)&sa, &len) != 0)
        die("getsockname");
    unsigned bound = sa.ss_family == AF_INET6 ? ntohs(((struct sockaddr_in6 *)&sa)->sin6_port)
                                              : ntohs(((struct sockaddr_in *)&sa)->sin_port);
    fprintf(stderr, "TCP %u\n", bound);
    fflush(stderr);
    int c;
    do {
        c = accept4(fd, NULL, NULL, SOCK_CLOEXEC);
    } while (c < 0 && errno == EINTR);
    if (c < 0)
        die("accept");
    close(fd);
    set_nodelay(c);
    return c;
}

static int open_unix(const char *path, int listen_mode)
{
    struct sockaddr_un sa = {0};
    sa.sun_family = AF_UNIX;
    if (strlen(path) >= sizeof sa.sun_path)
        die_msg("unix socket path too long");
    snprintf(sa.sun_path, sizeof sa.sun_path, "%s", path);
    int fd = socket(AF_UNIX, SOCK_STREAM | SOCK_CLOEXEC, 0);
    if (fd < 0)
        die("socket");
    if (!listen_mode) {
        if (connect(fd, (struct sockaddr *)&sa, sizeof sa) != 0)
            die("connect");
        return fd;
    }
    (void)unlink(path);
    if (bind(fd, (struct sockaddr *)&sa, sizeof sa) != 0)
        die("bind");
    if (listen(fd, 1) != 0)
        die("listen");
    fprintf(stderr, "UNIX %s\n", path);
    fflush(stderr);
    int c;
    do {
        c = accept4(fd, NULL, NULL, SOCK_CLOEXEC);
    } while (c < 0 && errno == EINTR);
    if (c < 0)
        die("accept");
    close(fd);
    (void)unlink(path);
    return c;
}

static int open_pty(void)
{
    int m = posix_openpt(O_RDWR | O_NOCTTY | O_CLOEXEC);
    if (m < 0 || grantpt(m) != 0 || unlockpt(m) != 0)
        die("posix_openpt");
    const char *name = ptsname(m);
    if (!name)
        die("ptsname");
    pty_slave = open(name, O_RDWR | O_NOCTTY | O_CLOEXEC);
    if (pty_slave < 0)
        die("open pty slave");
    struct termios tio;
    if (tcgetattr(pty_slave, &tio) != 0)
        die("tcgetattr");
    cfmakeraw(&tio); /* a byte link: no echo, no line editing, no CR/LF translation */
    if (tcsetattr(pty_slave, TCSANOW, &tio) != 0)
        die("tcsetattr");
    fprintf(stderr, "PTY %s\n", name);
    fflush(stderr);
    return m;
}

static void open_link(void)
{
    const char *s = link_spec;
    if (strcmp(s, "stdio") == 0) {
        link_in = STDIN_FILENO;
        link_out = STDOUT_FILENO;
    } else if (strcmp(s, "pty") == 0) {
        link_in = link_out = open_pty();
    } else if (strncmp(s, "tcp-listen:", 11) == 0) {
        link_in = link_out = open_tcp(s + 11, 1);
    } else if (strncmp(s, "tcp:", 4) == 0) {
        link_in = link_out = open_tcp(s + 4, 0);
    } else if (strncmp(s, "unix-listen:", 12) == 0) {
        link_in = link_out = open_unix(s + 12, 1);
    } else if (strncmp(s, "unix:", 5) == 0) {
        link_in = link_out = open_unix(s + 5, 0);
    } else if (strncmp(s, "fd:", 3) == 0) {
        char *end;
        long in = strtol(s + 3, &end, 10);
        if (*end != ',')
            die_msg("--link fd:IN,OUT needs two numbers");
        long out = strtol(end + 1, &end, 10);
        if (*end != '\0' || in < 0 || out < 0)
            die_msg("--link fd:IN,OUT needs two numbers");
        link_in = (int)in;
        link_out = (int)out;
        if (fcntl(link_in, F_GETFD) < 0 || fcntl(link_out, F_GETFD) < 0)
            die("--link fd");
    } else {
        fprintf(stderr, "mflc_fw: unknown link '%s'\n", s);
        exit(2);
    }
}

/* The peer went away: nothing more can arrive, so the program is done. */
static void link_eof(void)
{
    exit(0);
}

#ifdef __linux__
/* A raw CAN socket on iface, receiving only standard data frames of this node. */
static int open_socketcan(const char *iface)
{
    int fd = socket(PF_CAN, SOCK_RAW | SOCK_CLOEXEC, CAN_RAW);
    if (fd < 0)
        die("socket(PF_CAN)");
    struct ifreq ifr;
    memset(&ifr, 0, sizeof ifr);
    if (strlen(iface) >= sizeof ifr.ifr_name)
        die_msg("CAN interface name too long");
    snprintf(ifr.ifr_name, sizeof ifr.ifr_name, "%s", iface);
    if (ioctl(fd, SIOCGIFINDEX, &ifr) != 0)
        die(iface);
    struct can_filter f = {.can_id = can_node, .can_mask = 0x7u | CAN_EFF_FLAG | CAN_RTR_FLAG};
    if (setsockopt(fd, SOL_CAN_RAW, CAN_RAW_FILTER, &f, sizeof f) != 0)
        die("CAN_RAW_FILTER");
    struct sockaddr_can sa;
    memset(&sa, 0, sizeof sa);
    sa.can_family = AF_CAN;
    sa.can_ifindex = ifr.ifr_ifindex;
    if (bind(fd, (struct sockaddr *)&sa, sizeof sa) != 0)
        die("bind CAN");
    fprintf(stderr, "SOCKETCAN %s\n", iface);
    fflush(stderr);
    return fd;
}
#endif

void port_init(void)
{
    /* a closed peer shows up as EPIPE from write(), not as a signal */
    signal(SIGPIPE, SIG_IGN);
#ifdef __linux__
    if (socketcan_iface) {
        can_fd = open_socketcan(socketcan_iface);
        link_in = link_out = can_fd; /* port_idle() waits on it */
        t0_ns = now_ns();
        next_tick_ns = t0_ns + TICK_NS;
        return;
    }
#endif
    open_link();
    t0_ns = now_ns();
    next_tick_ns = t0_ns + TICK_NS;
}

size_t port_link_read(uint8_t *buf, size_t cap)
{
    if (cap == 0)
        return 0;
    struct pollfd p = {.fd = link_in, .events = POLLIN};
    int r = poll(&p, 1, 0);
    if (r <= 0)
        return 0; /* nothing pending (or EINTR: try again later) */
    ssize_t n = read(link_in, buf, cap);
    if (n > 0)
        return (size_t)n;
    if (n == 0 || (errno != EINTR && errno != EAGAIN))
        link_eof(); /* EOF, or EIO from a pty whose peer is gone */
    return 0;
}

/* port_link_peek(): one read() into a buffer, handed out until consumed */
static uint8_t peek_buf[4096];
static size_t peek_len, peek_off;

size_t port_link_peek(const uint8_t **data)
{
    if (peek_off == peek_len) {
        peek_off = peek_len = 0;
        peek_len = port_link_read(peek_buf, sizeof peek_buf);
    }
    *data = peek_buf + peek_off;
    return peek_len - peek_off;
}

void port_link_consume(size_t n)
{
    size_t left = peek_len - peek_off;
    peek_off += n < left ? n : left;
}

void port_link_write(const uint8_t *buf, size_t len)
{
    while (len > 0) {
        ssize_t n = write(link_out, buf, len);
        if (n < 0) {
            if (errno == EINTR)
                continue;
            if (errno == EAGAIN) { /* an inherited non-blocking fd: wait until writable */
                struct pollfd p = {.fd = link_out, .events = POLLOUT};
                (void)poll(&p, 1, -1);
                continue;
            }
            link_eof(); /* EPIPE / ECONNRESET: the peer closed */
        }
        buf += n;
        len -= (size_t)n;
    }
}

bool port_tick_due(void)
{
    int64_t now = now_ns();
    if (now < next_tick_ns)
        return false;
    if (now - next_tick_ns > TICK_MAX_BACKLOG_NS)
        next_tick_ns = now; /* resynchronise after a long stall */
    next_tick_ns += TICK_NS;
    return true;
}

uint32_t port_millis(void)
{
    return (uint32_t)((now_ns() - t0_ns) / 1000000LL);
}

void port_idle(void)
{
    int64_t wait = next_tick_ns - now_ns();
    if (wait <= 0)
        return;
    struct timespec ts = {.tv_sec = (time_t)(wait / NS_PER_S), .tv_nsec = (long)(wait % NS_PER_S)};
    struct pollfd p = {.fd = link_in, .events = POLLIN};
    (void)ppoll(&p, 1, &ts, NULL); /* returns on data, EOF/hang-up, the tick deadline or a signal */
}

uint8_t port_link_kind(void)
{
    return link_kind;
}

bool port_can_recv(port_can_frame_t *f)
{
    if (link_kind != PORT_LINK_CAN)
        return false;
#ifdef __linux__
    if (can_fd >= 0) {
        struct can_frame cf;
        ssize_t n = recv(can_fd, &cf, sizeof cf, MSG_DONTWAIT);
        if (n != (ssize_t)sizeof cf)
            return false; /* nothing pending (or a short read: not a classic frame) */
        f->flags = (uint8_t)(((cf.can_id & CAN_EFF_FLAG) ? PORT_CAN_EXT : 0u) | ((cf.can_id & CAN_RTR_FLAG) ? PORT_CAN_RTR : 0u));
        f->id = cf.can_id & ((cf.can_id & CAN_EFF_FLAG) ? CAN_EFF_MASK : CAN_SFF_MASK);
        f->len = cf.can_dlc > 8 ? 8 : cf.can_dlc;
        memcpy(f->data, cf.data, sizeof f->data);
        return true;
    }
#endif
    return slcan_link_recv(f);
}

bool port_can_send(const port_can_frame_t *f)
{
    if (link_kind != PORT_LINK_CAN)
        return false;
#ifdef __linux__
    if (can_fd >= 0) {
        struct can_frame cf;
        memset(&cf, 0, sizeof cf);
        cf.can_id = (f->flags & PORT_CAN_EXT) ? ((f->id & CAN_EFF_MASK) | CAN_EFF_FLAG) : (f->id & CAN_SFF_MASK);
        if (f->flags & PORT_CAN_RTR)
            cf.can_id |= CAN_RTR_FLAG;
        cf.can_dlc = f->len > 8 ? 8 : f->len;
        memcpy(cf.data, f->data, sizeof cf.data);
        for (int tries = 0; tries < 100; tries++) {
            if (write(can_fd, &cf, sizeof cf) == (ssize_t)sizeof cf)
                return true;
            if (errno != ENOBUFS && errno != EAGAIN && errno != EINTR)
                return false;
            struct pollfd p = {.fd = can_fd, .events = POLLOUT};
            (void)poll(&p, 1, 10); /* the interface's queue is full: wait for room, bounded */
        }
        return false;
    }
#endif
    return slcan_link_send(f);
}

uint8_t port_can_node(void)
{
    return can_node;
}

void port_can_status(port_can_status_t *s)
{
    if (link_kind != PORT_LINK_CAN) {
        *s = (port_can_status_t){0};
    } else if (can_fd >= 0) {
        /* SocketCAN: the interface's counters are the kernel's (`ip -details -statistics link show IFACE`);
         * reading them needs netlink, so only the state is given here */
        *s = (port_can_status_t){.state = PORT_CAN_STATE_ACTIVE};
    } else {
        slcan_link_status(s);
    }
}

void port_link_errors(uint32_t *overruns, uint32_t *framing)
{
    *overruns = 0; /* a byte stream without a UART: nothing is lost below the application */
    *framing = 0;
}

void port_watchdog_feed(void)
{
    /* no watchdog: a hung process is the supervisor's business (the harness times it out) */
}

uint8_t port_reset_cause(void)
{
    return PORT_RESET_POWER_ON; /* every start of the process is a fresh start */
}

bool port_boot_report(unsigned index, uint8_t *severity, uint16_t *code, char *text, size_t cap)
{
    (void)index;
    (void)severity;
    (void)code;
    (void)text;
    (void)cap;
    return false; /* nothing to report: a process starts clean */
}

uint8_t port_board(void)
{
    return PORT_BOARD_POSIX;
}

void port_exit(int code)
{
    fflush(stdout);
    exit(code);
}

int main(int argc, char **argv)
{
    for (int i = 1; i < argc; i++) {
        if (strcmp(argv[i], "--link") == 0 && i + 1 < argc) {
            link_spec = argv[++i];
        } else if (strncmp(argv[i], "--link=", 7) == 0) {
            link_spec = argv[i] + 7;
        } else if (strcmp(argv[i], "--bus") == 0 && i + 1 < argc) {
            const char *b = argv[++i];
            if (strcmp(b, "slcan") == 0) {
                link_kind = PORT_LINK_CAN;
            } else if (strncmp(b, "socketcan:", 10) == 0 && b[10] != '\0') {
#ifdef __linux__
                link_kind = PORT_LINK_CAN;
                socketcan_iface = b + 10;
#else
                fprintf(stderr, "mflc_fw: SocketCAN needs Linux\n");
                return 2;
#endif
            } else if (strcmp(b, "serial") == 0) {
                link_kind = PORT_LINK_SERIAL;
            } else {
                fprintf(stderr, "mflc_fw: unknown bus '%s' (serial, slcan or socketcan:IFACE)\n", b);
                return 2;
            }
        } else if (strcmp(argv[i], "--can-node") == 0 && i + 1 < argc) {
            char *end;
            long n = strtol(argv[++i], &end, 10);
            if (*end != '\0' || n < 1 || n > 7) {
                fprintf(stderr, "mflc_fw: --can-node must be 1..7, not '%s'\n", argv[i]);
                return 2;
            }
            can_node = (uint8_t)n;
        } else if (strcmp(argv[i], "--free-running") == 0 || strcmp(argv[i], "--lockstep") == 0) {
            /* the timer runs either way; the application selects the mode (see README.md) */
        } else if (strcmp(argv[i], "--help") == 0 || strcmp(argv[i], "-h") == 0) {
            usage(stdout, argv[0]);
            return 0;
        } else {
            fprintf(stderr, "mflc_fw: unknown argument '%s'\n", argv[i]);
            usage(stderr, argv[0]);
            return 2;
        }
    }
    port_init();
    app_run();
    port_exit(0);
    return 0;
}
