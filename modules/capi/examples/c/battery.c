/*
 * battery.c -- an example tca module in C: a battery (the C sibling of the Rust crate's
 * tca-battery and of the README's Python modules).
 *
 * Module NAME (default "battery", --name) handles:
 *   query     NAME.level   ()      -> double   the current level
 *   query     NAME.status  ()      -> Status   a struct: level, writes, drains, charges,
 *                                              sender (of the last drain), last_error
 *   inform    NAME.drain   double              level -= amount; written to the blackboard
 *   broadcast power.reset  double              every battery sets its level to it
 *   query     NAME.slow    double  -> double   sleep that many seconds, then answer (gives up,
 *                                              handler_failed, when the module closes)
 *   query     NAME.fail    string  -> string   always fails (handler_failed, with the text)
 *   command   NAME.charge  double              level += amount (capped at 1); a negative
 *                                              amount fails the node on purpose (task_failed,
 *                                              with data {amount, level})
 *   goal      NAME.recharge double             expands into two NAME.charge commands of
 *                                              half the amount each (children of its node)
 * Status = {level: double, writes: int, drains: int, charges: int, sender: string,
 *           last_error: string}
 *
 * Every change of the level is written to blackboard key KEY (default hero.battery,
 * --key); a write the blackboard refuses (a constraint, TCA_E_INCONSISTENT) keeps the
 * level and is reported in `last_error` and on stderr.
 *
 * Options: --name N, --connect ENDPOINT (default $TCA_CENTRAL), --level X (default 1.0),
 * --key K, --capacity C (handlers at once, default 4), --stdin-eof (also stop when
 * stdin closes). Serves until SIGTERM/SIGINT, then withdraws from central and exits 0.
 *
 * Build against the installed library (see CMakeLists.txt), or by hand:
 *   cc battery.c $(pkg-config --cflags --libs tca) -lpthread -o battery
 */
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include <tca.h>

#define MAXNAME 96

typedef struct {
    pthread_mutex_t lock;
    tca_module *m;
    const char *key;
    double level;
    long writes, drains, charges;
    char sender[128];
    char last_error[sizeof(((tca_error *)0)->message)];
    char charge_msg[MAXNAME + 16];
} battery;

/* Write the level to the blackboard; on refusal keep the old level (caller holds no lock). */
static int set_level(battery *b, double level, tca_error *err) {
    tca_value *v = tca_value_new_double(level);
    tca_code rc = tca_bb_set(b->m, b->key, v, NULL, err);
    tca_value_free(v);
    pthread_mutex_lock(&b->lock);
    if (rc == TCA_OK) {
        b->level = level;
        b->writes++;
    } else {
        snprintf(b->last_error, sizeof b->last_error, "%s", err->message);
        fprintf(stderr, "battery: the blackboard refused %s = %g: %s\n", b->key, level, err->message);
    }
    pthread_mutex_unlock(&b->lock);
    return rc == TCA_OK ? 0 : 1;
}

static double get_level(battery *b) {
    pthread_mutex_lock(&b->lock);
    double x = b->level;
    pthread_mutex_unlock(&b->lock);
    return x;
}

/* query NAME.level () -> double */
static int on_level(const tca_value *in, tca_value **out, tca_error *err, void *ud) {
    (void)in;
    (void)err;
    *out = tca_value_new_double(get_level(ud));
    return 0;
}

/* query NAME.status () -> Status: a struct reply built field by field. */
static int on_status(const tca_value *in, tca_value **out, tca_error *err, void *ud) {
    (void)in;
    (void)err;
    battery *b = ud;
    tca_value *st = tca_value_new_struct();
    pthread_mutex_lock(&b->lock);
    tca_value_struct_set(st, "level", tca_value_new_double(b->level));
    tca_value_struct_set(st, "writes", tca_value_new_int(b->writes));
    tca_value_struct_set(st, "drains", tca_value_new_int(b->drains));
    tca_value_struct_set(st, "charges", tca_value_new_int(b->charges));
    tca_value_struct_set(st, "sender", tca_value_new_string(b->sender));
    tca_value_struct_set(st, "last_error", tca_value_new_string(b->last_error));
    pthread_mutex_unlock(&b->lock);
    *out = st;
    return 0;
}

/* inform NAME.drain double: level -= amount (no reply). */
static int on_drain(const tca_value *in, tca_value **out, tca_error *err, void *ud) {
    (void)out;
    battery *b = ud;
    double amount;
    if (!tca_value_as_double(in, &amount)) {
        err->code = TCA_E_BAD_DATA;
        snprintf(err->message, sizeof err->message, "drain wants a double");
        return 1;
    }
    int rc = set_level(b, get_level(b) - amount, err);
    pthread_mutex_lock(&b->lock); /* counted once the level is written: status is never half-way */
    b->drains++;
    snprintf(b->sender, sizeof b->sender, "%s", tca_handler_sender());
    pthread_mutex_unlock(&b->lock);
    return rc;
}

/* broadcast power.reset double */
static int on_reset(const tca_value *in, tca_value **out, tca_error *err, void *ud) {
    (void)out;
    double level;
    if (!tca_value_as_double(in, &level)) {
        return 0;
    }
    return set_level(ud, level, err);
}

/* query NAME.slow double -> double: sleep in slices, giving up when the module closes
 * (tca_handler_killed: SIGTERM or tca_module_stop), so that closing never waits long. */
static int on_slow(const tca_value *in, tca_value **out, tca_error *err, void *ud) {
    (void)ud;
    double secs = 0, slept = 0;
    tca_value_as_double(in, &secs);
    const struct timespec slice = {0, 20 * 1000 * 1000};
    while (slept < secs) {
        if (tca_handler_killed()) {
            err->code = TCA_E_HANDLER_FAILED;
            snprintf(err->message, sizeof err->message, "stopped after %.2f of %.2f s: the battery is closing", slept,
                     secs);
            return 1;
        }
        nanosleep(&slice, NULL);
        slept += 0.02;
    }
    *out = tca_value_new_double(secs);
    return 0;
}

/* query NAME.fail string -> string: fails on purpose. */
static int on_fail(const tca_value *in, tca_value **out, tca_error *err, void *ud) {
    (void)out;
    (void)ud;
    const char *text = tca_value_as_string(in, NULL);
    err->code = TCA_E_HANDLER_FAILED;
    snprintf(err->message, sizeof err->message, "the battery cannot do \"%s\"", text ? text : "");
    return 1;
}

/* command NAME.charge double */
static int on_charge(const tca_value *in, tca_value **out, tca_error *err, void *ud) {
    battery *b = ud;
    double amount = 0;
    tca_value_as_double(in, &amount);
    if (amount < 0) {
        /* fail the node on purpose; the value left in *out is the failure's data */
        err->code = TCA_E_TASK_FAILED;
        snprintf(err->message, sizeof err->message, "cannot charge a negative amount (%g) at node %llu", amount,
                 (unsigned long long)tca_handler_node());
        tca_value *why = tca_value_new_struct();
        tca_value_struct_set(why, "amount", tca_value_new_double(amount));
        tca_value_struct_set(why, "level", tca_value_new_double(get_level(b)));
        *out = why;
        return 1;
    }
    if (tca_handler_killed()) {
        return 0;
    }
    double level = get_level(b) + amount;
    if (level > 1.0) {
        level = 1.0;
    }
    if (set_level(b, level, err) != 0) {
        return 1;
    }
    pthread_mutex_lock(&b->lock);
    b->charges++;
    pthread_mutex_unlock(&b->lock);
    return 0;
}

/* goal NAME.recharge double: two NAME.charge commands, children of the goal's node. */
static int on_recharge(const tca_value *in, tca_value **out, tca_error *err, void *ud) {
    (void)out;
    battery *b = ud;
    double amount = 0;
    tca_value_as_double(in, &amount);
    for (int i = 0; i < 2; i++) {
        tca_value *half = tca_value_new_double(amount / 2);
        tca_code rc = tca_execute_command(b->m, b->charge_msg, half, -1, NULL, err);
        tca_value_free(half);
        if (rc != TCA_OK) {
            return 1; /* err is filled: the goal fails with it */
        }
    }
    return 0;
}

int main(int argc, char **argv) {
    const char *name = "battery", *endpoint = NULL, *key = "hero.battery";
    double level = 1.0;
    unsigned capacity = 4;
    int stdin_eof = 0;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i];
        int has = i + 1 < argc;
        if (strcmp(a, "--name") == 0 && has) {
            name = argv[++i];
        } else if (strcmp(a, "--connect") == 0 && has) {
            endpoint = argv[++i];
        } else if (strcmp(a, "--level") == 0 && has) {
            level = atof(argv[++i]);
        } else if (strcmp(a, "--key") == 0 && has) {
            key = argv[++i];
        } else if (strcmp(a, "--capacity") == 0 && has) {
            capacity = (unsigned)atoi(argv[++i]);
        } else if (strcmp(a, "--stdin-eof") == 0) {
            stdin_eof = 1;
        } else {
            fprintf(stderr, "usage: battery [--name N] [--connect EP] [--level X] [--key K] [--capacity C] [--stdin-eof]\n");
            return 2;
        }
    }
    if (strlen(name) > MAXNAME) {
        fprintf(stderr, "battery: the name is too long\n");
        return 2;
    }

    battery b;
    memset(&b, 0, sizeof b);
    pthread_mutex_init(&b.lock, NULL);
    b.key = key;
    b.level = level;
    snprintf(b.charge_msg, sizeof b.charge_msg, "%s.charge", name);

    tca_error err;
    b.m = tca_module_new(name, endpoint, NULL, NULL, NULL, &err);
    if (b.m == NULL) {
        fprintf(stderr, "battery: %s\n", err.message);
        return 1;
    }
    char msg[MAXNAME + 16];
    struct {
        const char *suffix;
        int cls;
        const char *format, *reply_format;
        tca_handler_fn fn;
    } handlers[] = {
        {".level", TCA_QUERY, "", "double", on_level},
        {".status", TCA_QUERY, "", "Status", on_status},
        {".drain", TCA_INFORM, "double", "", on_drain},
        {".slow", TCA_QUERY, "double", "double", on_slow},
        {".fail", TCA_QUERY, "string", "string", on_fail},
        {".charge", TCA_COMMAND, "double", "", on_charge},
        {".recharge", TCA_GOAL, "double", "", on_recharge},
    };
    int rc = 1;
    if (tca_module_resource(b.m, name, capacity, &err) != TCA_OK ||
        tca_module_define_format(b.m, "Status",
                                 "{level: double, writes: int, drains: int, charges: int, sender: string, "
                                 "last_error: string}",
                                 &err) != TCA_OK) {
        fprintf(stderr, "battery: %s\n", err.message);
        goto out;
    }
    for (size_t i = 0; i < sizeof handlers / sizeof handlers[0]; i++) {
        snprintf(msg, sizeof msg, "%s%s", name, handlers[i].suffix);
        if (tca_module_handle(b.m, msg, handlers[i].cls, handlers[i].format, handlers[i].reply_format, handlers[i].fn, &b,
                              &err) != TCA_OK) {
            fprintf(stderr, "battery: %s\n", err.message);
            goto out;
        }
    }
    if (tca_module_handle(b.m, "power.reset", TCA_BROADCAST, "double", NULL, on_reset, &b, &err) != TCA_OK) {
        fprintf(stderr, "battery: %s\n", err.message);
        goto out;
    }
    if (tca_module_connect(b.m, &err) != TCA_OK) {
        fprintf(stderr, "battery: cannot connect: %s\n", err.message);
        goto out;
    }
    set_level(&b, level, &err); /* the first write; a refusal is reported, not fatal */
    if (stdin_eof) {
        tca_module_stop_on_stdin_eof(b.m);
    }
    fprintf(stderr, "battery: %s serving at %s (level %g on %s)\n", name, tca_module_address(b.m), level, key);
    /* Blocks until SIGTERM/SIGINT, tca_module_stop or stdin EOF; then withdraws from central. */
    rc = tca_module_run(b.m, &err) == TCA_OK ? 0 : 1;
    if (rc != 0) {
        fprintf(stderr, "battery: %s\n", err.message);
    }
    fprintf(stderr, "battery: %s stopped\n", name);
out:
    tca_module_free(b.m);
    pthread_mutex_destroy(&b.lock);
    return rc;
}
