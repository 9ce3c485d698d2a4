// An example tca module in C++17: a range sensor, like the README's Python "ranger".
//
// Messages it handles:
//   query   range        {x: double, y: double}        -> double   distance to the origin
//   query   scan         {n: int}                      -> {n: int, ranges: <double:n>}   n ranges, 1.0 .. n
//   query   scan.sum     {n: int, ranges: <double:n>}  -> double   sum (read through a span, no copy)
//   query   range.read   double (angle, rad)            -> {float, float}  the unit vector (a tuple struct)
//   query   range.quick  {x: double, y: double}        -> double   as range, run on zenoh's thread (inline)
//   query   scan.first   {n: int, ranges: <double:n>}  -> double   the first range (a View, cloned into the reply)
//   query   range.shutdown (none)                      -> boolean  stops the module (m.stop() from a handler)
//   query   range.fail   string                        -> string   throws: the sender gets handler_failed
//   query   range.slow   double (seconds)              -> double   sleeps, then answers
//   query   range.ask    {msg: string, data: string, timeout: double} -> double
//                                                      queries `msg` with `data` (JSON) and answers its reply:
//                                                      the nested call's error (timeout, module_died, ...)
//                                                      reaches the sender with its kind
//   inform  range.note   string                                    counted; range.notes answers how many
//   broadcast range.beacon string                                  counted; range.beacons answers how many
//   query   range.whoami (none)                        -> string   the sender's module name
//   command range.calibrate double                                 writes ranger.offset; a negative offset
//                                                                  fails the command on purpose (task_failed)
//   goal    range.survey double                                    expands into two range.calibrate commands
//                                                                  (the offset, then half of it), in sequence
//   query   range.sweep  double (seconds)              -> double   on resource `laser` (capacity 1): sweeps,
//                                                                  one at a time, then answers the seconds
// It handles two messages at once (Options::capacity; the laser, one) and writes the
// blackboard fact `ranger.ready` = true once connected.
//
// Build against the installed library (see CMakeLists.txt), run:  range_sensor [ENDPOINT]
// (default: $TCA_CENTRAL, else tcp/127.0.0.1:7447). Serves until SIGTERM/SIGINT.
#include <tca.hpp>

#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <memory>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

int main(int argc, char** argv) {
    try {
        tca::Options opts;
        if (argc > 1) opts.endpoint = argv[1];
        opts.capacity = 2;  // range.slow must not hold up the others
        tca::Module m("ranger", opts);

        m.handle("range", tca::query, "{x: double, y: double}", "double", [](const tca::Value& p) {
            return std::hypot(p["x"].as<double>(), p["y"].as<double>());
        });

        m.handle_query("scan", "{n: int}", "{n: int, ranges: <double:n>}", [](const tca::Value& p) {
            const auto n = p["n"].as<std::int64_t>();
            if (n < 0) throw std::invalid_argument("scan: n must be >= 0, not " + std::to_string(n));
            std::vector<double> ranges(static_cast<std::size_t>(n));
            for (std::size_t i = 0; i < ranges.size(); ++i) ranges[i] = 1.0 + static_cast<double>(i);
            return tca::Value{{"n", n}, {"ranges", ranges}};
        });

        m.handle_query("scan.sum", "{n: int, ranges: <double:n>}", "double", [](const tca::Value& p) {
            double sum = 0.0;
            for (double r : p["ranges"].as_span<double>()) sum += r;  // borrowed from the value
            return sum;
        });

        m.handle("range.read", tca::query, "double", "{float, float}", [](const tca::Value& angle) {
            const double a = angle.as<double>();
            return tca::Value::array({static_cast<float>(std::cos(a)), static_cast<float>(std::sin(a))});
        });

        m.handle("range.quick", tca::query, "{x: double, y: double}", "double", [](const tca::Value& p) {
            return std::hypot(p["x"].as<double>(), p["y"].as<double>());
        }, /*inline_handler=*/true);

        m.handle_query("scan.first", "{n: int, ranges: <double:n>}", "double", [](const tca::Value& p) {
            return p["ranges"][0];  // a tca::View into the input: the reply is a copy of it
        });

        m.handle_query("range.shutdown", "", "boolean", [&m] {
            m.stop();  // run() returns once this handler has answered
            return true;
        });

        m.handle_query("range.fail", "string", "string", [](const tca::Value& p) -> tca::Value {
            throw std::runtime_error("cannot range " + p.as<std::string>());
        });

        m.handle_query("range.slow", "double", "double", [](const tca::Value& p) {
            const double s = p.as<double>();
            std::this_thread::sleep_for(std::chrono::duration<double>(s));
            return s;
        });

        // A handler that sends: the module may be used from inside its handlers.
        m.handle_query("range.ask", "{msg: string, data: string, timeout: double}", "double", [&m](const tca::Value& p) {
            tca::Value data = tca::Value::from_json(p["data"].as<std::string>());
            return m.query(p["msg"].as<std::string>(), data, p["timeout"].as<double>()).as<double>();
        });

        auto notes = std::make_shared<std::atomic<int>>(0);
        m.handle_inform("range.note", "string", [notes](const tca::Value&) { ++*notes; });
        m.handle_query("range.notes", "", "int", [notes] { return notes->load(); });

        auto beacons = std::make_shared<std::atomic<int>>(0);
        m.handle_broadcast("range.beacon", "string", [beacons](const tca::Value&) { ++*beacons; });
        m.handle_query("range.beacons", "", "int", [beacons] { return beacons->load(); });

        m.handle_query("range.whoami", "", "string", [] { return tca::this_handler::sender(); });

        m.handle_command("range.calibrate", "double", [&m](const tca::Value& offset) {
            const double d = offset.as<double>();
            if (d < 0)  // fails the node on purpose, with data for whoever handles the failure
                throw tca::TaskFailed("range.calibrate: a negative offset (" + std::to_string(d) + ")",
                                      tca::Value{{"offset", d}});
            m.bb().set("ranger.offset", d);
        });

        m.handle_goal("range.survey", "double", [&m](const tca::Value& offset) {
            const double d = offset.as<double>();
            m.execute_command("range.calibrate", d);  // children of this goal's node
            m.execute_command("range.calibrate", d / 2);
        });

        // The laser is a resource of its own: one sweep at a time, queued at central,
        // while the module's other handlers go on.
        m.resource("laser", 1);
        m.handle_on("laser", "range.sweep", tca::query, "double", "double", [](const tca::Value& secs) {
            std::this_thread::sleep_for(std::chrono::duration<double>(secs.as<double>()));
            return secs.as<double>();
        });

        m.connect();
        m.bb().set("ranger.ready", true);
        std::fprintf(stderr, "range_sensor: serving as %s on %s\n", m.name().c_str(), m.address().c_str());
        m.run();  // until SIGTERM/SIGINT or m.stop()
        return 0;
    } catch (const tca::Error& e) {
        std::fprintf(stderr, "range_sensor: %s: %s\n", e.kind(), e.what());
        return 1;
    }
}
